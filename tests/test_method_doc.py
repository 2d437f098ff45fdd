"""docs/method.md walks through carl.py by name: every function, class or method it names in code type exists."""
import re
from pathlib import Path

import carl

DOC = Path(__file__).resolve().parents[1] / "docs" / "method.md"


def named(text: str) -> list[str]:
    """The code-type words that look like Python names (options such as `--penalty vmax` and files are not)."""
    return [word for word in re.findall(r"`([^`]+)`", text)
            if re.fullmatch(r"[A-Za-z_]\w*(\.\w+)?", word) and not word.endswith(".py")]


def resolves(name: str) -> bool:
    """A module-level name of carl.py, one of its classes' attributes, or a method of its Backbone interface."""
    owner, _, attribute = name.rpartition(".")
    if owner:
        return hasattr(getattr(carl, owner, None), attribute)
    return hasattr(carl, name) or hasattr(carl.Backbone, name)


def test_a_name_that_is_not_carls_is_caught():
    assert named("`CARL.update`, `--penalty vmax`, `carl.py` and `nope`") == ["CARL.update", "nope"]
    assert resolves("CARL.update") and resolves("act") and not resolves("nope") and not resolves("CARL.nope")


def test_every_name_the_method_page_gives_is_in_carl_py():
    names = named(DOC.read_text())
    assert len(names) >= 15 and "CostCritic.fqe_step" in names
    assert [name for name in names if not resolves(name)] == []
