"""One schema of decoder options: the Rust `DecodeConfig`. The Python declaration
(`tplsd.DecodeOptions`), its docstring, the README table and the CLI flags are checked against it
field by field, so that a new option is one Rust field, one doc line and this test."""

import re
import typing
from pathlib import Path

import pytest

import tplsd
from tplsd import cli

ROOT = Path(__file__).resolve().parents[1]
MODEL_OWNED = set(cli.MODEL_OWNED_OPTIONS)


def rust_fields():
    return list(tplsd.decoder_options("tplsd"))


def test_python_declaration_has_the_rust_fields_in_order():
    assert list(typing.get_type_hints(tplsd.DecodeOptions)) == rust_fields()
    assert set(tplsd.decoder_options("mlsd")) == set(rust_fields())


@pytest.mark.parametrize("preset", ["tplsd", "mlsd"])
def test_python_types_take_the_rust_values(preset):
    hints = typing.get_type_hints(tplsd.DecodeOptions)
    for name, value in tplsd.decoder_options(preset).items():
        allowed = set(_flatten(hints[name]))
        if isinstance(value, list):  # a pair (scale)
            assert tuple in allowed or typing.Tuple in allowed, name
            continue
        kind = type(value)
        assert kind in allowed or (kind is int and float in allowed and bool not in allowed), (name, value, allowed)


def _flatten(t):
    args = typing.get_args(t)
    if not args:
        return [t]
    origin = typing.get_origin(t)
    if origin is typing.Union:
        return [x for a in args for x in _flatten(a)]
    return [origin]


def test_each_field_has_one_doc_line():
    doc = tplsd.DecodeOptions.__doc__
    assert re.findall(r"^    - ``(\w+)``", doc, flags=re.M) == rust_fields()


def _readme_value(text):
    text = text.replace(" (off)", "")
    words = {"None": None, "True": True, "False": False}
    return words[text] if text in words else _num(text)


def _num(text):
    return int(text) if text.lstrip("-").isdigit() else float(text)


def test_readme_table_lists_every_field_with_the_presets_values():
    rows = re.findall(r"^\| `(\w+)` \| .* \| (.+?) \| (.+?) \|$", (ROOT / "README.md").read_text(), flags=re.M)
    rows = [r for r in rows if r[0] in rust_fields() or r[0] in ("tplsd", "mlsd")]
    assert [r[0] for r in rows] == rust_fields()
    for name, tp, ml in rows:
        for preset, shown in (("tplsd", tp), ("mlsd", ml)):
            want = tplsd.decoder_options(preset)[name]
            got = _readme_value(shown)
            if isinstance(want, (list, tuple)):  # scale: one number for both axes
                want = want[0] if want[0] == want[1] else want
            assert got == (pytest.approx(want, rel=1e-6) if isinstance(want, float) else want), (name, preset, shown)


@pytest.mark.parametrize("command", ["detect", "export"])
def test_cli_flags_are_the_decoder_options_that_are_not_the_models(command):
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices[command]
    flags = {a.dest for a in sub._actions}
    fields = set(rust_fields())
    assert fields - MODEL_OWNED <= flags, sorted(fields - MODEL_OWNED - flags)
    assert not (MODEL_OWNED & flags), sorted(MODEL_OWNED & flags)
    assert MODEL_OWNED < fields
