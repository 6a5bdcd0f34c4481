"""Package hygiene: stubs cover the compiled module, the CLI's help is there."""

import re

import tplsd
from conftest import REPO
from tplsd import _core
from tplsd.cli import build_parser


def test_stubs_declare_every_public_name_of_the_extension():
    stub = (REPO / "python/tplsd/_core.pyi").read_text()
    declared = set(re.findall(r"^(?:def|class) (\w+)", stub, re.M)) | set(re.findall(r"^(\w+):", stub, re.M))
    public = {n for n in dir(_core) if not n.startswith("_")} | {"__version__"}
    assert public - declared - {"__version__"} == set()
    assert "__version__" in declared


def test_cli_help_lists_the_commands(capsys):
    parser = build_parser()
    text = parser.format_help()
    assert all(c in text for c in ("detect", "eval", "train", "export", "synth"))
    assert tplsd.__version__


def test_package_data_is_installed():
    """The bundled configs and the default model sit inside the installed package."""
    root = __import__("pathlib").Path(tplsd.__file__).parent
    assert {p.stem for p in (root / "train" / "configs").glob("*.toml")} == {"lite", "res34", "hg", "tiny"}
    assert (root / "train" / "recipes" / "default.toml").is_file()
    assert (root / "models" / "default.onnx").is_file()
