"""Every reference in the repository resolves inside the repository.

A file (code, docs, tests, config, README) may cite a file of this repository (`docs/model.md#ccm`,
`emiff_core/model/ccm.py`), the paper, or the official code's public repository and path. It may not cite
documents that are not shipped (the design notes and specs the project was started from, their section
signs), nor a path or a docs/ section that does not exist. This test lists every offending line.
"""
from __future__ import annotations

import re
import subprocess
from functools import lru_cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TEXT_SUFFIXES = {".py", ".md", ".yaml", ".yml", ".toml", ".xml", ".txt", ".cfg", ".ini", ".sh", ""}
SKIP_DIRS = {".git", ".venv", "__pycache__", ".pytest_cache", "build", "dist", "node_modules"}
TOP_DIRS = ("docs", "emiff_core", "emiff_cli", "emiff_infra_node", "emiff_vehicle_node", "msg_codec", "ros_runtime", "replay",
            "tests", "bench", "config")

# Built from pieces so that this file does not match itself.
SECTION_SIGN = "\u00a7"
FORBIDDEN = re.compile("|".join([
    re.escape(SECTION_SIGN),
    r"(?<![\w-])(?:\.\./)*" + "sha" + r"red/",
    r"(?<![\w-])" + "sp" + r"ec/[\w-]+\.md",
    r"\b" + "ARCHI" + r"TECTURE\.md",
    r"\b" + "STY" + r"LE\.md",
]))
REPO_PATH = re.compile(r"(?<![\w./:-])((?:" + "|".join(TOP_DIRS) + r")/[\w./-]*\w)(#[\w-]+)?(?![\w*{])")
MD_LINK = re.compile(r"\]\((?!https?:|mailto:|#)([^)\s#]+)(#[^)\s]+)?\)")
MD_ANCHOR_ONLY = re.compile(r"\]\((#[^)\s]+)\)")


def repo_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                             capture_output=True, text=True, check=True).stdout.splitlines()
        paths = [ROOT / p for p in out]
    except (OSError, subprocess.CalledProcessError):   # not a git checkout: walk it
        paths = [p for p in ROOT.rglob("*") if not SKIP_DIRS.intersection(p.relative_to(ROOT).parts)]
    return sorted(p for p in paths if p.is_file() and p.suffix in TEXT_SUFFIXES)


def slug(heading: str) -> str:
    """GitHub's anchor of a markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    text = heading.strip().lower().replace("`", "")
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


@lru_cache(maxsize=None)
def anchors(md: Path) -> frozenset[str]:
    seen: dict[str, int] = {}
    out = set()
    in_code = False
    for line in md.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            in_code = not in_code
        m = re.match(r"#{1,6}\s+(.*)", line)
        if m and not in_code:
            s = slug(m[1])
            n = seen.get(s, 0)
            seen[s] = n + 1
            out.add(s if n == 0 else f"{s}-{n}")
    return frozenset(out)


def _resolve(path: str, src: Path) -> Path | None:
    for base in (ROOT, src.parent):
        p = base / path
        if p.exists():
            return p
    return None


def _check_target(path: str, anchor: str | None, src: Path) -> str | None:
    p = _resolve(path, src)
    if p is None:
        return f"{path}: no such file or folder"
    if anchor and p.suffix == ".md" and anchor[1:] not in anchors(p):
        return f"{path}{anchor}: no such section (sections: {', '.join(sorted(anchors(p)))})"
    return None


def problems_of(src: Path, text: str) -> list[str]:
    rel = src.relative_to(ROOT)
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        for m in FORBIDDEN.finditer(line):
            out.append(f"{rel}:{n}: cites {m[0]!r}, which the repository does not contain: {line.strip()}")
        for m in REPO_PATH.finditer(line):
            err = _check_target(m[1], m[2], src)
            if err:
                out.append(f"{rel}:{n}: {err}: {line.strip()}")
        if src.suffix == ".md":
            for m in MD_LINK.finditer(line):
                err = _check_target(m[1], m[2], src)
                if err:
                    out.append(f"{rel}:{n}: link {err}: {line.strip()}")
            for m in MD_ANCHOR_ONLY.finditer(line):
                if m[1][1:] not in anchors(src):
                    out.append(f"{rel}:{n}: link to a section {m[1]} this page does not have: {line.strip()}")
    return out


def test_checker_finds_what_it_must():
    """The checker itself: each kind of bad reference is reported, good ones are not."""
    src = ROOT / "emiff_core" / "model" / "ccm.py"
    bad = ["(" + "spec/" + f"emiff_model.md {SECTION_SIGN}5)", f"see {SECTION_SIGN}3", "../" + "shared/spec",
           "ARCHI" + "TECTURE.md", "STY" + "LE.md", "docs/no_such_page.md", "emiff_core/model/no_such.py",
           "docs/model.md#no-such-section"]
    for ref in bad:
        assert problems_of(src, f"x = 1  # {ref}\n"), ref
    good = ["docs/model.md#ccm", "emiff_core/model/ccm.py", "tests/core", "config/infra_node.yaml",
            "https://github.com/AIR-THU/DAIR-V2X/blob/main/docs/eva_transmission_cost.md",
            "`mmdet3d/models/necks/dcn.py` of github.com/Bosszhe/EMIFF", "tests/core/test_*.py"]
    for ref in good:
        assert not problems_of(src, f"x = 1  # {ref}\n"), ref
    assert problems_of(ROOT / "docs" / "model.md", "[x](architecture.md#no-such-section)\n")
    assert not problems_of(ROOT / "docs" / "model.md", "[x](architecture.md#the-feature-frame)\n")
    assert slug("MCA: MFC and MFS") == "mca-mfc-and-mfs" and slug("EMIFF's protocol") == "emiffs-protocol"


def test_every_reference_resolves_inside_the_repository():
    files = repo_files()
    assert len(files) > 50 and ROOT / "README.md" in files
    problems = []
    for src in files:
        if src == Path(__file__).resolve():
            continue
        try:
            text = src.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        problems += problems_of(src, text)
    assert not problems, f"{len(problems)} references do not resolve:\n" + "\n".join(problems)
