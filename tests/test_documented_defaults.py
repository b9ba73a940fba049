"""The README's table of documented defaults is the code's defaults (mcengine/params.py)."""

import math
import re
from pathlib import Path

import pytest
import yaml

from mcengine.control.family import param_at
from mcengine.params import Params

README = Path(__file__).resolve().parents[1] / "README.md"
ROW = re.compile(r"^\| `([a-z_]+(?:\.[a-z_0-9]+)+)` \| `([^`]+)` \|", re.M)


def _documented() -> list[tuple[str, str]]:
    rows = ROW.findall(README.read_text())
    assert len(rows) >= 10, "the README's defaults table is missing"
    return rows


@pytest.mark.parametrize("key,value", _documented())
def test_documented_default_is_the_code_default(key, value):
    code = param_at(Params(), key)
    doc = yaml.safe_load(value.replace("π", "pi"))
    if isinstance(doc, str) and "pi" in doc:
        doc = eval(doc, {"pi": math.pi})  # noqa: S307 - README literals such as pi/3
    if isinstance(code, tuple):
        doc = tuple(doc)
    if isinstance(code, float):
        assert code == pytest.approx(doc, rel=1e-9), key
    else:
        assert code == doc, key
