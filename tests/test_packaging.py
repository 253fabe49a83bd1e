"""Every package folder is installed under `onevla` (a regular, non-editable install too)."""

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("sim", "model", "train", "eval", "tools", "assets")


def test_every_package_folder_is_listed_in_pyproject():
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    mapping = setuptools["package-dir"]
    for layer in LAYERS:
        for init in (ROOT / layer).rglob("__init__.py"):
            folder = init.parent.relative_to(ROOT).as_posix()
            name = "onevla." + folder.replace("/", ".")
            assert name in setuptools["packages"], f"{folder} is not packaged as {name}"
            # setuptools' rule: the longest mapped prefix, then the rest of the name as folders
            prefix = max((p for p in mapping if name == p or name.startswith(p + ".")), key=len)
            resolved = "/".join([mapping[prefix], *name[len(prefix) :].split(".")[1:]])
            assert resolved == folder, f"package-dir resolves {name} to {resolved}, not {folder}"


def test_shipped_tokenizer_is_package_data():
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    patterns = setuptools["package-data"]["onevla.assets"]
    shipped = {
        p.relative_to(ROOT / "assets").as_posix() for p in (ROOT / "assets" / "tokenizer").glob("*.json")
    }
    covered = {
        p.relative_to(ROOT / "assets").as_posix() for pat in patterns for p in (ROOT / "assets").glob(pat)
    }
    assert "tokenizer/tokenizer.json" in shipped and shipped <= covered


def _imported_after(statement: str) -> set[str]:
    import subprocess
    import sys

    code = f"import sys; {statement}; print(' '.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(out.stdout.split())


def test_model_never_imports_the_simulator():
    """model/ never imports mujoco or sim/: it knows the action layout only through its config."""
    modules = _imported_after("import onevla.model.modeling, onevla.model.processor")
    assert "mujoco" not in modules and not any(m.startswith("onevla.sim") for m in modules)


def test_sim_never_imports_torch():
    """A user who only wants the environments, the datasets or the viewer needs no torch."""
    statement = "import onevla.sim.recording.generate, onevla.sim.viewer.nav, onevla.sim.dm_adapter"
    modules = _imported_after(statement)
    assert "torch" not in modules and "transformers" not in modules


def test_the_command_line_is_built_without_torch():
    """`onevla --help` (and every verb's --help) parses the config classes only: they import no torch."""
    from onevla.tools.cli import VERBS

    modules = _imported_after("import " + ", ".join(sorted({module for module, _, _ in VERBS.values()})))
    assert "torch" not in modules and "transformers" not in modules


def test_the_model_stack_is_an_extra():
    """`pip install onevla-sim` gives the envs, datasets and viewer; torch comes with `.[model]`."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    heavy = ("torch", "torchvision", "transformers")
    base = {re.split(r"[<>=\[ ]", dep)[0] for dep in project["dependencies"]}
    extra = {re.split(r"[<>=\[ ]", dep)[0] for dep in project["optional-dependencies"]["model"]}
    assert not base & set(heavy) and set(heavy) <= extra
