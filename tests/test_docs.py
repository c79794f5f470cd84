"""The documentation is self-contained and names only what exists (fast, no jax compilation).

(a) No Python or Markdown file of the project points outside the repository:
    no "DESIGN.md", no "../shared" or "shared/reference" path, no "issue <number>".
(b) Every ``docs/<name>.md``, ``tests/<name>.py`` and ``benchmarks/<name>.py``
    path named in a docstring or comment of jaxsusp/ and inverse/ exists.
    Also: every such path named anywhere in docs/*.md exists, and every section
    cited as ``docs/<name>.md "Title"`` (or ``docs/<name>.md, "Title"``) is a
    heading of that page; the module map of docs/architecture.md lists exactly the
    modules of jaxsusp/ and inverse/.
(c) Every fully qualified name in backticks in docs/*.md (``jaxsusp.<module>.<name>``,
    ``inverse.<module>.<name>``, ``jaxsusp.<name>``, ``inverse.<name>``, possibly
    followed by attributes) resolves by import + getattr.
"""
from __future__ import annotations

import importlib
import io
import pathlib
import re
import tokenize

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCANNED_DIRS = ("jaxsusp", "inverse", "tests", "benchmarks", "docs", "examples")
SCANNED_FILES = ("README.md",)
SOURCE_PACKAGES = ("jaxsusp", "inverse")

# (a): references that do not resolve inside the repository.
_OUTSIDE = re.compile(r"DESIGN\.md|\.\./shared|shared/reference|\bissues?\s*#?\s*\d+", re.IGNORECASE)
# (b): repository paths cited in prose.
_PATH = re.compile(r"(?<![\w/.])((?:docs/[\w\-]+\.md)|(?:tests|benchmarks)/[\w\-]+\.py)")
# (b): paths named in the docs (results files too), and cited sections.
_DOC_PATH = re.compile(r"(?<![\w/.])((?:docs|tests|benchmarks|examples|data)/[\w\-/.]*\w\.(?:py|md|json|png|toml|csv))")
_SECTION = re.compile(r"docs/([\w\-]+\.md),?\s*\"([^\"]+)\"")
# (c): fully qualified names in backticks.
_QUALNAME = re.compile(r"`((?:jaxsusp|inverse)(?:\.[A-Za-z_]\w*)+)`")


def _project_files(suffixes=(".py", ".md")):
    files = [ROOT / name for name in SCANNED_FILES if (ROOT / name).is_file()]
    for d in SCANNED_DIRS:
        base = ROOT / d
        if base.is_dir():
            files.extend(p for p in sorted(base.rglob("*")) if p.is_file() and p.suffix in suffixes)
    return [f for f in files if f != pathlib.Path(__file__).resolve()]


def _rel(path):
    return path.relative_to(ROOT).as_posix()


def _prose_of_python(path):
    """(line, text) of the comments and string literals (docstrings) of a .py file."""
    out = []
    src = path.read_text(encoding="utf-8")
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type in (tokenize.COMMENT, tokenize.STRING):
            out.append((tok.start[0], tok.string))
    return out


def test_no_reference_outside_the_repository():
    bad = []
    for path in _project_files():
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for m in _OUTSIDE.finditer(line):
                bad.append(f"{_rel(path)}:{lineno}: {m.group(0)!r}")
    assert not bad, "references outside the repository:\n" + "\n".join(bad)


def test_cited_repository_paths_exist():
    missing = []
    for pkg in SOURCE_PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            for lineno, text in _prose_of_python(path):
                for m in _PATH.finditer(text):
                    if not (ROOT / m.group(1)).is_file():
                        missing.append(f"{_rel(path)}:{lineno}: {m.group(1)}")
    assert not missing, "cited files that do not exist:\n" + "\n".join(missing)


def test_paths_named_in_the_docs_exist():
    missing = []
    for path in sorted((ROOT / "docs").glob("*.md")):
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for m in _DOC_PATH.finditer(line):
                if not (ROOT / m.group(1)).exists():
                    missing.append(f"{_rel(path)}:{lineno}: {m.group(1)}")
    assert not missing, "paths named in docs/ that do not exist:\n" + "\n".join(missing)


def _headings(page):
    path = ROOT / "docs" / page
    if not path.is_file():
        return None
    return {line.lstrip("#").strip().lower() for line in path.read_text(encoding="utf-8").splitlines()
            if line.startswith("#")}


def test_cited_doc_sections_exist():
    bad = []
    for pkg in SOURCE_PACKAGES + ("tests", "benchmarks"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            for lineno, text in _prose_of_python(path):
                for m in _SECTION.finditer(text):
                    heads = _headings(m.group(1))
                    if heads is None or m.group(2).strip().lower() not in heads:
                        bad.append(f"{_rel(path)}:{lineno}: docs/{m.group(1)} \"{m.group(2)}\"")
    assert not bad, "cited sections that are not headings of docs/:\n" + "\n".join(bad)


_MODULE_ROW = re.compile(r"^\| `((?:jaxsusp|inverse)/[\w]+\.py)` \|", re.MULTILINE)


def test_architecture_module_map_matches_the_packages():
    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    mapped = set(_MODULE_ROW.findall(text))
    actual = {_rel(p) for pkg in SOURCE_PACKAGES for p in (ROOT / pkg).glob("*.py")}
    assert not sorted(actual - mapped), f"modules missing from docs/architecture.md: {sorted(actual - mapped)}"
    assert not sorted(mapped - actual), f"docs/architecture.md maps modules that do not exist: {sorted(mapped - actual)}"


def _doc_names():
    names = set()
    for path in sorted((ROOT / "docs").glob("*.md")):
        names.update(_QUALNAME.findall(path.read_text(encoding="utf-8")))
    return sorted(names)


def _resolve(qualname):
    """Import the longest importable module prefix, then getattr the rest."""
    parts = qualname.split(".")
    for k in range(len(parts), 0, -1):
        modname = ".".join(parts[:k])
        try:
            obj = importlib.import_module(modname)
        except ModuleNotFoundError as err:
            if err.name is not None and not modname.startswith(err.name) and err.name != modname:
                raise  # a dependency is missing, not the module named in the docs
            continue
        for attr in parts[k:]:
            obj = getattr(obj, attr)
        return obj
    raise ModuleNotFoundError(qualname)


def test_docs_exist():
    for name in ("README.md", "physics.md", "numerics.md", "architecture.md"):
        assert (ROOT / "docs" / name).is_file(), f"docs/{name} is missing"


@pytest.mark.parametrize("qualname", _doc_names())
def test_documented_names_resolve(qualname):
    try:
        _resolve(qualname)
    except (ImportError, AttributeError) as err:
        pytest.fail(f"`{qualname}` named in docs/ does not resolve: {err!r}")


def test_docs_name_some_functions():
    assert len(_doc_names()) > 50
