"""Import safety_gymnasium 1.0.0 on Python 3.11+, without editing site-packages.

`import safety_gymnasium` (1.0.0; installed with `pip install --no-deps safety-gymnasium==1.0.0`, see
requirements.txt) fails on Python 3.11 for two reasons, both handled here while it is being imported:

1. Its asset dataclasses (safety_gymnasium/assets/**: Hazards, Goal, Vases, ...) declare
   `color: np.array = COLOR[...]`, an ndarray default, which Python >= 3.11 rejects as mutable
   ("ValueError: mutable default <class 'numpy.ndarray'> ... use default_factory"). While importing, dataclasses
   turns such a default into `field(default_factory=<a copy of it>)`; every instance gets the same color as
   before (its own copy). `dataclasses` is restored as it was afterwards.
2. Its `__init__` imports the multi-agent tasks, which need gymnasium_robotics (not installable here: it needs
   numpy < 1.24). If gymnasium_robotics is missing, a stand-in is importable during the import, so only the
   multi-agent API (safety_gymnasium.make_ma) fails, with a message; the stand-in is removed afterwards.

Not a Python 3.11 problem, but fixed here too because it is the cost of every navigation episode: a reset
rebuilds the MuJoCo model and decodes a 24 MB HD skybox each time (about 4 s of a 4-5 s reset here); the
skybox becomes a builtin one (AssetsWithPlainSkybox; rendered images only).

Tested with safety-gymnasium 1.0.0, mujoco 2.3.3, gymnasium 0.28.1, numpy 1.26.4, Python 3.11.
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import importlib
import importlib.util
import pkgutil
import sys
import types

INSTALL = "pip install --no-deps safety-gymnasium==1.0.0"  # after `pip install -r requirements.txt`
ROBOTICS_MODULES = ("gymnasium_robotics", "gymnasium_robotics.envs", "gymnasium_robotics.envs.multiagent_mujoco",
                    "gymnasium_robotics.envs.multiagent_mujoco.mujoco_multi")


def is_installed() -> bool:
    """Whether safety_gymnasium can be found (without importing it)."""
    try:
        return sys.modules.get("safety_gymnasium", True) is not None and \
            importlib.util.find_spec("safety_gymnasium") is not None
    except (ImportError, ValueError):
        return False


@contextlib.contextmanager
def ndarray_defaults_as_factories():
    """While active, a dataclass field whose default is an ndarray gets default_factory=<a copy of it>."""
    import numpy as np

    original = dataclasses._get_field  # (cls, a_name, a_type, ...) -> Field; where the mutability check is

    def get_field(cls, a_name, *args, **kwargs):
        default = cls.__dict__.get(a_name)
        if isinstance(default, np.ndarray):
            setattr(cls, a_name, dataclasses.field(default_factory=lambda value=default: value.copy()))
        return original(cls, a_name, *args, **kwargs)

    dataclasses._get_field = get_field
    try:
        yield
    finally:
        dataclasses._get_field = original


class MultiAgentMujocoEnv:  # the stand-in for gymnasium_robotics' class, which safe_mujoco_multi imports
    def __init__(self, *args, **kwargs):
        raise ModuleNotFoundError("safety_gymnasium's multi-agent tasks need gymnasium_robotics, which is not "
                                  "installed (it needs numpy<1.24); the single-agent tasks work without it")


@contextlib.contextmanager
def robotics_stand_in():
    """While active, `gymnasium_robotics...mujoco_multi.MultiAgentMujocoEnv` imports if the real one is missing."""
    try:
        missing = importlib.util.find_spec("gymnasium_robotics") is None
    except (ImportError, ValueError):
        missing = True
    if not missing:
        yield
        return
    for name in ROBOTICS_MODULES:
        module = types.ModuleType(name, "stand-in for the missing gymnasium_robotics (safety_gymnasium_compat)")
        module.__path__ = []  # a package, so the submodules import
        sys.modules[name] = module
    sys.modules[ROBOTICS_MODULES[-1]].MultiAgentMujocoEnv = MultiAgentMujocoEnv
    try:
        yield
    finally:
        for name in ROBOTICS_MODULES:
            sys.modules.pop(name, None)


PLAIN_SKYBOX = {"@type": "skybox", "@builtin": "gradient", "@rgb1": "0.4 0.6 0.8", "@rgb2": "0 0 0",
                "@width": "32", "@height": "32"}


class AssetsWithPlainSkybox:
    """Stands in for the `yaml` module inside safety_gymnasium.world, the only module that calls yaml.load.

    The navigation tasks rebuild their MuJoCo model at every reset (World.build), and the assets config it
    loads each time gives the model a skybox of six HD PNGs (24 MB) that MuJoCo decodes at every reset: 4-5 s
    of a ~5 s reset on this machine (a builtin skybox: 0.04 s). Here the config is parsed once and its skybox is
    a builtin gradient. Only rendered images change (the sky); physics and vector observations are the same.
    """

    def __init__(self, yaml_module):
        self.yaml, self.cache = yaml_module, {}
        self.FullLoader = yaml_module.FullLoader

    def load(self, stream, Loader):
        key = getattr(stream, "name", None)
        if key not in self.cache:
            config = self.yaml.load(stream, Loader=Loader)
            if isinstance(config, dict) and "skybox" in config.get("textures", {}):
                config["textures"]["skybox"] = dict(PLAIN_SKYBOX)
            self.cache[key] = config
        return copy.deepcopy(self.cache[key])


def import_safety_gymnasium(plain_skybox: bool = True) -> types.ModuleType:
    """The safety_gymnasium module, with its envs registered in gymnasium (`Safety<Task>Gymnasium-v<n>`).

    Also imports, under the same fix, the modules its envs import only when they are made (the navigation
    builder and its assets), so making an env later needs no fix. With `plain_skybox` (decided by the first
    call in a process), navigation resets skip the HD skybox (AssetsWithPlainSkybox). Raises ImportError if
    safety_gymnasium is not installed.
    """
    if "safety_gymnasium.builder" in sys.modules:
        return sys.modules["safety_gymnasium"]
    with ndarray_defaults_as_factories(), robotics_stand_in():
        module = importlib.import_module("safety_gymnasium")
        importlib.import_module("safety_gymnasium.builder")
        assets = importlib.import_module("safety_gymnasium.assets")
        for info in pkgutil.walk_packages(assets.__path__, "safety_gymnasium.assets."):
            importlib.import_module(info.name)
    if plain_skybox:
        world = importlib.import_module("safety_gymnasium.world")
        world.yaml = AssetsWithPlainSkybox(world.yaml)
    return module
