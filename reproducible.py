"""The same bits on any x86-64 CPU with AVX2: pin the numeric libraries' code paths before they load.

numpy, torch (ATen, MKL, oneDNN) and OpenBLAS each pick their kernels by the CPU they find, so an AVX-512 or AMX
machine sums and multiplies floats in another order than an AVX2 one, and a dataset build or a training run drifts
apart bit by bit. Each library reads one environment variable, once, when it loads; importing this module first
(every script of the project does, before numpy or torch) sets them to the AVX2 paths where the CPU has AVX2 and
the user has not set them already. Child processes (collect.py's learners, sweep.py's runs) inherit them. The
thread count is the other half: MKL splits its sums by thread, so the same bits need the same --threads (1 by
default; collect.py's learners run one each).

Compiled physics (pybullet, MuJoCo) and the C library's maths have no such switch; the byte-pinning test
(tests/test_reproducible.py) is what says whether a CPU computes the same. CARL_CPU_PINS=0 turns the pins off.
"""
from __future__ import annotations

import os
import platform
import sys

# variable -> (value, the module whose import loads the library that reads it)
PINS = {
    # MKL's AVX2 kernels, as MKL picks on AMD CPUs. Not MKL_CBWR: any value of it (AUTO too) switches MKL's
    # matrix-vector products to other kernels, and every file built on AMD so far would change
    "MKL_ENABLE_INSTRUCTIONS": ("AVX2", "torch"),
    "ATEN_CPU_CAPABILITY": ("avx2", "torch"),  # ATen's vectorized kernels
    "ONEDNN_MAX_CPU_ISA": ("AVX2", "torch"),  # oneDNN's JIT kernels
    "OPENBLAS_CORETYPE": ("Haswell", "numpy"),  # the OpenBLAS in numpy's and scipy's wheels
    # numpy's SIMD dispatch: numpy 1.26's AVX-512 targets (a name it does not dispatch makes it warn)
    "NPY_DISABLE_CPU_FEATURES": ("AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX AVX512_CLX AVX512_CNL "
                                 "AVX512_ICL", "numpy"),
}
NEEDED_ONLY_WITH = {"NPY_DISABLE_CPU_FEATURES": "avx512f"}  # without AVX-512 numpy has nothing to disable
FLAGS_THAT_MATTER = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_tile", "amx_bf16")


def cpu() -> dict:
    """This machine's CPU: its model name and which of the flags that change a kernel's choice it has."""
    fields = {}
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                key, _, value = line.partition(":")
                fields.setdefault(key.strip(), value.strip())
                if key.strip() == "flags":
                    break  # the first core's fields are enough
    except OSError:
        pass
    flags = set(fields.get("flags", "").split())
    return {"model": fields.get("model name", platform.processor() or platform.machine()),
            "vendor": fields.get("vendor_id", ""), "family": fields.get("cpu family", ""),
            "model_number": fields.get("model", ""),
            "flags": [flag for flag in FLAGS_THAT_MATTER if flag in flags]}


def pin() -> dict[str, str]:
    """Set each pin not already set (CARL_CPU_PINS=0: none) and return the pins in force with their values. A pin
    whose library loaded before it is not in force, and neither is any on a CPU without AVX2."""
    if os.environ.get("CARL_CPU_PINS", "1") == "0" or "avx2" not in cpu()["flags"]:
        return {}
    in_force = {}
    for name, (value, module) in applicable_pins().items():
        if module in sys.modules and name not in os.environ:
            continue  # too late: the library chose its kernels when it loaded
        in_force[name] = os.environ.setdefault(name, value)
    return in_force


def applicable_pins() -> dict[str, tuple[str, str]]:
    """The pins this CPU needs: all of them, but numpy's AVX-512 switch on a CPU without AVX-512."""
    flags = cpu()["flags"]
    return {name: pin for name, pin in PINS.items() if NEEDED_ONLY_WITH.get(name, "avx2") in flags}


IN_FORCE = pin()


def describe() -> dict:
    """What a build's summary and a run's config.json record of the machine: the CPU and the pins in force."""
    return {"cpu": cpu(), "pins": IN_FORCE}


def warning() -> str | None:
    """One line where the bytes may differ from an AVX2 machine's: no AVX2, pins off, or a library loaded first."""
    if "avx2" not in cpu()["flags"]:
        return "this CPU has no AVX2: builds and runs may give other bytes than the README's"
    if os.environ.get("CARL_CPU_PINS", "1") == "0":
        return "CARL_CPU_PINS=0: builds and runs may give other bytes than the README's"
    missing = sorted(set(applicable_pins()) - set(IN_FORCE))
    if missing:
        return f"not pinned ({', '.join(missing)}): builds and runs may give other bytes than the README's"
    return None
