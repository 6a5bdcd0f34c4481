"""One schema of decoder options: the Rust `DecodeConfig`. The Python declaration
(`tplsd.DecodeOptions` and its group `tplsd.Refine`), their docstrings, the README table and the CLI
flags are checked against it field by field, so that a new option is one Rust field, one doc line
and this test."""

import re
import typing
from pathlib import Path

import pytest

import tplsd
from tplsd import cli

ROOT = Path(__file__).resolve().parents[1]
MODEL_OWNED = set(cli.MODEL_OWNED_OPTIONS)
GROUPS = {"refine": tplsd.Refine}  # a field of DecodeConfig that is a struct, and its declaration


def rust_fields():
    return list(tplsd.decoder_options("tplsd"))


def flat(options):
    """``{"alpha": ..., "refine.snap_px": ...}``: a group's fields by their dotted names."""
    return {f"{k}.{f}" if isinstance(v, dict) else k: w for k, v in options.items()
            for f, w in (v.items() if isinstance(v, dict) else [(None, v)])}


def test_python_declaration_has_the_rust_fields_in_order():
    assert list(typing.get_type_hints(tplsd.DecodeOptions)) == rust_fields()
    assert set(tplsd.decoder_options("mlsd")) == set(rust_fields())
    groups = {k for k, v in tplsd.decoder_options().items() if isinstance(v, dict)}
    assert groups == set(GROUPS)
    for name, decl in GROUPS.items():
        assert list(typing.get_type_hints(decl)) == list(tplsd.decoder_options()[name]), name


def _hints():
    hints = {k: v for k, v in typing.get_type_hints(tplsd.DecodeOptions).items() if k not in GROUPS}
    for name, decl in GROUPS.items():
        hints.update({f"{name}.{f}": t for f, t in typing.get_type_hints(decl).items()})
    return hints


@pytest.mark.parametrize("preset", ["tplsd", "mlsd"])
def test_python_types_take_the_rust_values(preset):
    hints = _hints()
    values = flat(tplsd.decoder_options(preset))
    assert set(values) == set(hints)
    for name, value in values.items():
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
    for name, decl in GROUPS.items():
        assert re.findall(r"^    - ``(\w+)``", decl.__doc__, flags=re.M) == list(tplsd.decoder_options()[name])


def _readme_value(text):
    text = text.replace(" (off)", "")
    words = {"None": None, "True": True, "False": False}
    return words[text] if text in words else _num(text)


def _num(text):
    return int(text) if text.lstrip("-").isdigit() else float(text)


def test_readme_table_lists_every_field_with_the_presets_values():
    fields = list(flat(tplsd.decoder_options("tplsd")))
    rows = re.findall(r"^\| `([\w.]+)` \| .* \| (.+?) \| (.+?) \|$", (ROOT / "README.md").read_text(), flags=re.M)
    rows = [r for r in rows if r[0] in fields]
    assert [r[0] for r in rows] == fields
    for name, tp, ml in rows:
        for preset, shown in (("tplsd", tp), ("mlsd", ml)):
            want = flat(tplsd.decoder_options(preset))[name]
            got = _readme_value(shown)
            if isinstance(want, (list, tuple)):  # scale: one number for both axes
                want = want[0] if want[0] == want[1] else want
            assert got == (pytest.approx(want, rel=1e-6) if isinstance(want, float) else want), (name, preset, shown)


@pytest.mark.parametrize("command", ["detect", "export"])
def test_cli_flags_are_the_decoder_options_that_are_not_the_models(command):
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices[command]
    flags = {a.dest for a in sub._actions}
    # a group's fields are flags by their own names (--snap-px for refine.snap_px)
    fields = {k.rpartition(".")[2] for k in flat(tplsd.decoder_options())}
    assert fields - MODEL_OWNED <= flags, sorted(fields - MODEL_OWNED - flags)
    assert not (MODEL_OWNED & flags), sorted(MODEL_OWNED & flags)
    assert MODEL_OWNED < set(rust_fields())
    assert not (MODEL_OWNED & set(GROUPS))


def test_cli_flags_of_a_group_become_that_group():
    args = cli.build_parser().parse_args(["detect", "x.png", "--merge-px", "1.5", "--top-k", "9"])
    assert cli._decoder_flags(args) == {"top_k": 9, "refine": {"merge_px": 1.5}}
    args = cli.build_parser().parse_args(["detect", "x.png"])
    assert cli._decoder_flags(args) == {}
