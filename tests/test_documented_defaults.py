"""docs/configs.md's key tables are the schema: every key, and every default, as the code has them.

Rows of the form ``| `key` | `default` | ... |`` (or ``| `key` | required | ... |``) anywhere in
docs/configs.md are read. Every such key must exist in ``Params`` (mcengine/params.py) or in
``StudyConfig`` (mcengine/config/schema.py), every key of those models must have a row, and
each row's default must equal the code's.
"""

import math
import re
from pathlib import Path

import pytest
import yaml
from pydantic import BaseModel

from mcengine.config.schema import LEAVES, StudyConfig, _section_model
from mcengine.params import Params

CONFIGS_MD = Path(__file__).resolve().parents[1] / "docs" / "configs.md"
ROW = re.compile(r"^\| `([a-z_][A-Za-z_0-9]*(?:\.[A-Za-z_0-9]+)*)` \| (`[^`]*`|required) \|", re.M)
REQUIRED = object()


def _schema_fields() -> dict:
    """Dotted key -> pydantic FieldInfo for every documented key: the Params leaves, the
    study's own keys, and the keys of the study's sections (seeds, design, boundary, ...)."""
    fields = {path: leaf.info for path, leaf in LEAVES.items()}
    for name, info in StudyConfig.model_fields.items():
        if name in Params.model_fields:
            continue
        fields[name] = info
        sub = _section_model(info.annotation)
        if sub is not None:
            for key, subinfo in sub.model_fields.items():
                fields[f"{name}.{key}"] = subinfo
    return fields


FIELDS = _schema_fields()


def _rows() -> list[tuple[str, str]]:
    rows = ROW.findall(CONFIGS_MD.read_text(encoding="utf-8"))
    assert len(rows) >= 50, "docs/configs.md's key tables are missing"
    return rows


def _parse(cell: str):
    if cell == "required":
        return REQUIRED
    text = cell.strip("`")
    if text in ("inf", "-inf"):
        return float(text)
    if "pi" in text:
        return eval(text, {"pi": math.pi})  # noqa: S307 - documented literals such as pi/3
    value = yaml.safe_load(text)
    if isinstance(value, str):
        try:
            return float(value)  # YAML 1.1 reads 1e8 as a string
        except ValueError:
            return value
    return value


def _code_default(info):
    if info.is_required():
        return REQUIRED
    return info.get_default(call_default_factory=True)


def test_every_schema_key_is_documented_and_every_documented_key_exists():
    documented = {key for key, _ in _rows()}
    missing = sorted(set(FIELDS) - documented)
    unknown = sorted(documented - set(FIELDS))
    assert not missing, f"keys of the schema missing from docs/configs.md: {missing}"
    assert not unknown, f"keys in docs/configs.md that the schema does not have: {unknown}"


@pytest.mark.parametrize("key,cell", _rows())
def test_documented_default_is_the_code_default(key, cell):
    if key not in FIELDS:
        pytest.skip("unknown key: reported by the test above")
    code = _code_default(FIELDS[key])
    doc = _parse(cell)
    if code is REQUIRED or doc is REQUIRED:
        assert code is doc, f"{key}: documented {cell}, code {'required' if code is REQUIRED else code!r}"
    elif isinstance(code, BaseModel):  # a section with defaults (seeds, ray): written `{}`
        assert doc == {}, key
    elif isinstance(code, bool) or code is None or isinstance(code, str):
        assert doc == code, key
    elif isinstance(code, float):
        assert isinstance(doc, (int, float)) and not isinstance(doc, bool), key
        assert doc == pytest.approx(code, rel=1e-9) or (math.isinf(code) and doc == code), key
    elif isinstance(code, tuple):
        assert tuple(doc) == pytest.approx(code, rel=1e-9), key
    else:
        assert doc == code, key
