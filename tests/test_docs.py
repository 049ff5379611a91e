"""The repository is self-contained: no reference to a path outside it, and the documentation's links resolve.

A clone has only what git tracks. The design and the facts the project relies on are docs/design.md and
docs/facts.md; the paper is cited in full there and in the README. So no tracked text file may point at the
inputs the project was first built from (a sibling ``shared`` directory, the machine's work directory, their
upper-case design and facts files) or at numbered items of a tracker a clone cannot see: say what is meant, or
cite the docs page that describes it. Every relative link in README.md and docs/*.md must reach a tracked
file, and every ``docs/design.md §N`` or ``docs/facts.md §N`` citation must name a section with an anchor.
"""

from __future__ import annotations

import re
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

SKIP: frozenset[str] = frozenset()
"""Files exempt from the reference check (none: every tracked file is checked)."""

# Written so that this file does not match them itself.
OUTSIDE = [
    ("the sibling shared directory", re.compile(r"\.\./shared")),
    ("the machine's work directory", re.compile(r"/wor[k]/")),
    ("an outside design or facts file", re.compile(r"(?<!docs/)\b(?:DESIGN|FACTS)\.md")),
    ("a numbered tracker item", re.compile(r"\b[Ii]ssues?\b[ \t]*[:#]?[ \t]*#?\d")),
    ("a tracker item by name", re.compile(r"\([Ii]ssue:")),
]

LINK = re.compile(r"!?\[(?:[^\]\n]|\n(?!\n))*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
REF_DEF = re.compile(r"^\s{0,3}\[[^\]\n]+\]:\s*<?(\S+?)>?(?:\s|$)", re.M)
FENCE = re.compile(r"^(```|~~~).*?^\1", re.M | re.S)
CODE_SPAN = re.compile(r"`[^`\n]*`")
SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")
CITE = re.compile(r"docs/(design|facts)\.md((?:\s*(?:,|-|–|and)?\s*§\d+(?:\.\d+)*)+)")
ANCHOR = re.compile(r"<a id=\"(s[0-9.]+)\"></a>")


def _tracked() -> list[str]:
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=60
        ).stdout
    except (OSError, subprocess.SubprocessError):
        pytest.skip("not a git checkout")
    return [p for p in out.decode().split("\0") if p]


def _text(rel: str) -> str | None:
    """The file's text, or None for a binary, a file that is not UTF-8 or one missing from the work tree."""
    try:
        data = (ROOT / rel).read_bytes()
    except OSError:
        return None
    if b"\0" in data:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def _tracked_lines() -> Iterator[tuple[str, int, str]]:
    """(path, line number, line) of every tracked text file but those in SKIP."""
    for rel in _tracked():
        if rel in SKIP:
            continue
        text = _text(rel)
        if text is not None:
            for n, line in enumerate(text.splitlines(), 1):
                yield rel, n, line


def test_no_reference_outside_the_repository() -> None:
    bad: list[str] = []
    for rel, n, line in _tracked_lines():
        for what, rx in OUTSIDE:
            if rx.search(line):
                bad.append(f"{rel}:{n}: {what}: {line.strip()[:120]}")
    assert not bad, "references to what a clone does not have:\n" + "\n".join(bad)


def _links(md: str) -> list[str]:
    md = CODE_SPAN.sub("", FENCE.sub("", md))
    return LINK.findall(md) + REF_DEF.findall(md)


def _markdown_pages() -> list[str]:
    return ["README.md", *sorted(p for p in _tracked() if re.fullmatch(r"docs/[^/]+\.md", p))]


def test_relative_links_in_the_docs_reach_tracked_files() -> None:
    tracked = set(_tracked())
    dirs = {parent.as_posix() for p in tracked for parent in Path(p).parents}
    bad: list[str] = []
    for page in _markdown_pages():
        text = _text(page)
        assert text is not None, page
        for target in _links(text):
            if SCHEME.match(target) or target.startswith("#"):
                continue
            path = target.split("#", 1)[0].split("?", 1)[0]
            resolved = (ROOT / page).parent / path
            try:
                rel = resolved.resolve().relative_to(ROOT).as_posix()
            except ValueError:
                bad.append(f"{page}: {target}: outside the repository")
                continue
            if rel not in tracked and rel not in dirs:
                bad.append(f"{page}: {target}: no tracked file {rel}")
    assert not bad, "broken links:\n" + "\n".join(bad)


def test_section_citations_name_anchored_sections() -> None:
    anchors = {}
    for page in ("design", "facts"):
        text = _text(f"docs/{page}.md")
        assert text is not None, f"docs/{page}.md"
        anchors[page] = set(ANCHOR.findall(text))
        assert anchors[page], f"docs/{page}.md has no section anchors"
    bad: list[str] = []
    for rel, n, line in _tracked_lines():
        for page, sections in CITE.findall(line):
            for sec in re.findall(r"§(\d+(?:\.\d+)*)", sections):
                if f"s{sec}" not in anchors[page]:
                    bad.append(f"{rel}:{n}: docs/{page}.md §{sec} has no anchor")
    assert not bad, "citations of missing sections:\n" + "\n".join(bad)
