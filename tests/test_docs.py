"""The documentation's references lead somewhere: every relative link and every repository
path named in the README, docs/ and studies/README.md is a file of the repository."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: A markdown link [text](target); the target's anchor and title are not part of the path.
LINK = re.compile(r"\[[^\]\n]*\]\(([^)\s#]+)(?:#[^)\s]*)?(?:\s+\"[^\"]*\")?\)")
#: A path from the repository root, as the pages name files in prose, in backticks and in
#: commands: the folders that hold the code, its inputs and its pages.  Outputs (data/,
#: figures a command writes) are not checked: a page may name a file before it is made.
REPO_PATH = re.compile(
    r"(?<![\w./-])((?:docs|studies|benchmarks|sweeps|scenes|tests|jaxcompact|\.ci)"
    r"/[\w./-]*?\.(?:md|py|toml|json|png|pdf))(?![\w/-])")


def pages() -> list[Path]:
    found = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    index = ROOT / "studies" / "README.md"
    return found + ([index] if index.is_file() else [])


def broken_references(page: Path) -> list[str]:
    """The references of one page that name no file: links relative to the page's folder,
    repository paths relative to the root."""
    text = page.read_text()
    broken = []
    for target in LINK.findall(text):
        if re.match(r"[a-z]+:", target):  # a URL, not a file of the repository
            continue
        if not (page.parent / target).is_file():
            broken.append(f"link {target}")
    for path in REPO_PATH.findall(text):
        if not (ROOT / path).is_file():
            broken.append(f"path {path}")
    return broken


def test_every_link_and_repository_path_in_the_docs_resolves():
    broken = {str(page.relative_to(ROOT)): refs for page in pages()
              if (refs := broken_references(page))}
    assert broken == {}


def test_a_broken_reference_is_found(tmp_path):
    page = tmp_path / "page.md"
    (tmp_path / "there.md").write_text("")
    page.write_text("[here](there.md) [gone](missing.md) `docs/physics.md`\n"
                    "    python studies/no_such_study.py table\n"
                    "see `benchmarks/nowhere.py`, sweeps/quick.toml and [web](https://x.org)\n")
    assert broken_references(page) == ["link missing.md", "path studies/no_such_study.py",
                                       "path benchmarks/nowhere.py"]


def test_every_study_is_in_the_index():
    index = (ROOT / "studies" / "README.md").read_text()
    scripts = sorted(p.name for p in (ROOT / "studies").glob("*.py"))
    assert [name for name in scripts if f"studies/{name}" not in index] == []
