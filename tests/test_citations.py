"""The repository cites only files it holds: every path to one of its folders named in code, comments or docs
exists, and every bare `name.py` / `name.md` is the name of a file in it (a design note that lives outside
the repository, or a module since renamed, fails here)."""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
THIS = Path(__file__).resolve().relative_to(ROOT).as_posix()
TOP_FOLDERS = r"(?:sim|model|train|eval|tools|assets|onevla|docs|tests|studies|\.ci)"
PATH = re.compile(r"(?<![\w./-])(" + TOP_FOLDERS + r"/(?:[\w-]+/)*[\w-]+\.(?:py|md|png|json|toml))\b")
BARE = re.compile(r"(?<![\w./-])([\w-]+\.(?:py|md))\b")
# Files the project writes into its output directories (not files of the repository).
WRITTEN = {"table.md", "ablation.md", "study.md"}


def missing_citations(path: str, text: str, tracked: set[str]) -> list[str]:
    """`file:line: ref` for each reference in `text` (of tracked file `path`) to a file the repo lacks."""
    names = {Path(t).name for t in tracked}
    folder = Path(path).parent
    out = []
    for match in PATH.finditer(text):
        ref = match.group(1)
        if ref not in tracked and (folder / ref).as_posix() not in tracked and not (ROOT / ref).is_dir():
            out.append(f"{path}:{text[: match.start()].count(chr(10)) + 1}: {ref}")
    for match in BARE.finditer(text):
        if match.group(1) not in names | WRITTEN:
            out.append(f"{path}:{text[: match.start()].count(chr(10)) + 1}: {match.group(1)}")
    return out


def _tracked() -> set[str]:
    return set(subprocess.check_output(["git", "ls-files"], cwd=ROOT, text=True).split())


def test_every_cited_file_exists():
    tracked = _tracked()
    sources = [  # this file's own examples cite missing files on purpose
        t
        for t in sorted(tracked)
        if (t.endswith((".py", ".md", ".toml")) or t in ("Makefile", ".ci/run")) and t != THIS
    ]
    missing = [
        m
        for t in sources
        if (ROOT / t).is_file()
        for m in missing_citations(t, (ROOT / t).read_text(), tracked)
    ]
    assert not missing, "references to files the repository does not hold:\n" + "\n".join(missing)


def test_the_check_catches_a_missing_note_and_a_renamed_module():
    tracked = {"sim/gl.py", "sim/nav/env.py", "docs/usage.md"}
    text = "see NOTES.md and gl.py\nthe env (sim/nav/nav_env.py), docs/usage.md, env.py\n"
    assert set(missing_citations("sim/x.py", text, tracked)) == {
        "sim/x.py:1: NOTES.md",
        "sim/x.py:2: sim/nav/nav_env.py",
    }
