"""Every package folder is installed under `onevla` (a regular, non-editable install too)."""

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
            assert mapping.get(name) == folder, f"package-dir must map {name} to {folder}"
