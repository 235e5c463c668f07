"""The documents cannot drift silently from the tree: every module is in the architecture
document, every name it gives a module exists there, and every repository file or folder a
document cites exists."""

import ast
import functools
import importlib.util
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "jaxnormals"
ARCHITECTURE = ROOT / "docs" / "ARCHITECTURE.md"
#: File endings that name a file, not an attribute, after a dot (``RUN/config.json``).
FILE_ENDINGS = {"json", "jsonl", "md", "py", "txt", "npy", "ply", "xyz", "las", "laz", "e57",
                "pcd", "png", "sh", "toml", "csv", "normals", "pidx", "pts", "off", "obj",
                "stl", "yaml", "cfg", "gz", "zip", "npz", "curv"}
_TICKED = re.compile(r"`([^`\n]+)`")
_LINKED = re.compile(r"\]\(([^)\s]+)\)")
_PATH_LIKE = re.compile(r"(?<![\w./~-])((?:\.\./|\./)?[\w.-]+(?:/[\w.*<>{}-]*)*)")
#: A document by its conventional upper-case name (``METHOD.md``, ``docs/ARCHITECTURE.md``),
#: not a file a command writes (``results.md``).
_DOC_FILE = re.compile(r"(?<![\w/.-])((?:\.\./)*(?:[\w-]+/)*[A-Z][A-Z0-9_]*(?:[-.][\w]+)?\.md)\b")


def _modules() -> list[tuple[str, ...]]:
    """Every module of the package as parts below it: ('errors',), ('io', 'ply'),
    ('datasets',) for a subpackage; no __init__ or __main__."""
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        if parts[-1] == "__main__":
            continue
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if parts:
            found.append(parts)
    return found


def _documents() -> list[Path]:
    """The repository's markdown documents: none under hidden or build folders, none that git
    ignores (the reports `evaluate.py` writes under a developer's results/ are not the
    repository's, and a clean clone has none)."""
    return sorted(p for p in ROOT.rglob("*.md")
                  if not any(part.startswith(".") or part.endswith(".egg-info")
                             for part in p.relative_to(ROOT).parts) and not _ignored(p))


def _named(parts: tuple[str, ...], text: str) -> bool:
    """Whether `text` names the module: ``pkg.mod`` or ``pkg/mod`` anywhere, or a line that
    holds both ``pkg``/``pkg/`` and ``mod`` in backticks (a table row listing a package's
    modules); a top-level module by its name."""
    dotted, slashed = ".".join(parts), "/".join(parts)
    for line in text.splitlines():
        ticked = {t.strip().rstrip("/").removesuffix(".py").removeprefix("jaxnormals.")
                  .removeprefix("jaxnormals/") for t in _TICKED.findall(line)}
        if dotted in ticked or slashed in ticked:
            return True
        if re.search(rf"(?<![\w.]){re.escape(dotted)}\.\w", line):
            return True
        if len(parts) > 1 and parts[-1] in ticked and ".".join(parts[:-1]) in ticked:
            return True
    return False


def test_the_architecture_names_every_module_of_the_package():
    text = ARCHITECTURE.read_text()
    missing = [".".join(parts) for parts in _modules() if not _named(parts, text)]
    assert not missing, f"docs/ARCHITECTURE.md does not name: {', '.join(missing)}"


def _top_level_names(parts: tuple[str, ...]) -> set[str] | None:
    """The names a module or package defines or imports at its top level (its submodules
    too), read from its source without importing it; None when it is not a module."""
    folder = PACKAGE.joinpath(*parts)
    source = folder / "__init__.py" if folder.is_dir() else folder.with_suffix(".py")
    if not source.is_file():
        return None
    names = {p.stem for p in folder.glob("*.py")} | {p.name for p in folder.iterdir()
                                                   if p.is_dir()} if folder.is_dir() else set()
    for node in ast.walk(ast.parse(source.read_text())):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.add(node.name)
        elif isinstance(node, ast.Assign | ast.AnnAssign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names |= {t.id for t in targets if isinstance(t, ast.Name)}
        elif isinstance(node, ast.Import | ast.ImportFrom):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
    return names


def _module_references(text: str) -> set[tuple[tuple[str, ...], str]]:
    """(module parts, attribute) of every ``module.attribute`` the text gives, for modules
    of the package (``io.save_cloud``, ``datasets.builtin.ensure_builtin``)."""
    modules = {parts for parts in _modules()}
    found = set()
    for match in re.finditer(r"(?<![\w./-])(?:jaxnormals\.)?([a-z_]\w*(?:\.\w+)+)", text):
        chain = match.group(1).split(".")
        for cut in range(len(chain) - 1, 0, -1):
            parts = tuple(chain[:cut])
            if parts in modules:
                if chain[cut] not in FILE_ENDINGS:
                    found.add((parts, chain[cut]))
                break
    return found


def test_every_name_the_architecture_gives_a_module_exists():
    stale = sorted(f"{'.'.join(parts)}.{attr}"
                   for parts, attr in _module_references(ARCHITECTURE.read_text())
                   if attr not in (_top_level_names(parts) or set()))
    assert not stale, f"docs/ARCHITECTURE.md names what the code does not have: {stale}"


@functools.cache
def _ignored(path: Path) -> bool:
    """True for what git ignores (a developer's data/, runs/, results/): such a folder is not
    part of the repository, so a word that starts with its name is not a path it cites."""
    try:
        return subprocess.run(["git", "check-ignore", "-q", str(path)], cwd=ROOT,
                              capture_output=True).returncode == 0
    except OSError:  # no git: every entry counts
        return False


def _cited_paths(text: str, folder: Path = ROOT) -> set[str]:
    """Repository paths a document in `folder` cites: link targets, and words in backticks
    or prose whose first part is a top-level entry of the repository (``bench/README.md``,
    ``jaxnormals/weights/default``, ``docs/``) or of `folder` (``results/X.jsonl`` in
    bench/README.md), or that name a markdown document."""
    top = {p.name for base in {ROOT, folder} for p in base.iterdir()
           if not p.name.startswith(".") and not _ignored(p)}
    cited = {t for t in _LINKED.findall(text) if "://" not in t and not t.startswith("#")}
    for word in _PATH_LIKE.findall(re.sub(r"https?://\S+", " ", text)):
        word = word.rstrip(".,:;)")
        if "/" in word and word.split("/")[0] in top:
            cited.add(word)
    cited |= set(_DOC_FILE.findall(re.sub(r"https?://\S+", " ", text)))
    return {c.split("#")[0] for c in cited if not re.search(r"[*<>{}]|\.\.\.", c)}


def _exists(cited: str, document: Path) -> bool:
    if cited.startswith("../") and not (ROOT / cited).resolve().is_relative_to(ROOT):
        return True   # outside the repository (a path from its root), said to be so
    return any((base / cited).exists() for base in (ROOT, document.parent)) or \
        ("/" not in cited and any(ROOT.rglob(cited)))


@pytest.mark.parametrize("document", _documents(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_repository_path_a_document_cites_exists(document):
    missing = sorted(c for c in _cited_paths(document.read_text(), document.parent)
                     if not _exists(c, document))
    assert not missing, f"{document.relative_to(ROOT)} cites what is not in the repository: " \
                        f"{missing}"


def test_no_source_file_cites_a_document_that_is_not_in_the_repository():
    bad = []
    sources = [*PACKAGE.rglob("*.py"), *ROOT.glob("*.py"), *ROOT.glob("bench/*.py"),
               *ROOT.glob("configs/*.py"), *ROOT.glob("tests/*.py")]
    for path in sorted(p for p in sources if p != Path(__file__).resolve()):
        for cited in _DOC_FILE.findall(path.read_text()):
            if not _exists(cited, path):
                bad.append(f"{path.relative_to(ROOT)}: {cited}")
    assert not bad, f"documents cited but not in the repository: {bad}"


def test_the_checks_themselves_catch_drift(tmp_path):
    # A module left out, a stale function name and a missing file are each found.
    text = ARCHITECTURE.read_text()
    assert not _named(("runtime",), text.replace("`runtime`", "`rt`").replace("runtime", "rt"))
    refs = _module_references("io.no_such_reader and `inference.Model` and RUN/config.json")
    assert refs == {(("io",), "no_such_reader"), (("inference",), "Model")}
    assert "no_such_reader" not in _top_level_names(("io",))
    assert "Model" in _top_level_names(("inference",))
    doc = ROOT / "README.md"
    assert not _exists("docs/NOT_HERE.md", doc) and not _exists("METHOD.md", doc)
    assert _cited_paths("see `bench/README.md`, METHOD.md and runs/quick") == \
        {"bench/README.md", "METHOD.md"}


def test_the_benchmark_tables_are_those_the_results_files_give():
    # bench/README.md's marked tables equal what bench/tables.py writes from bench/results/.
    spec = importlib.util.spec_from_file_location("bench_tables", ROOT / "bench" / "tables.py")
    tables = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tables)
    text = (ROOT / "bench" / "README.md").read_text()
    assert set(re.findall(r"<!-- table: ([\w-]+) -->", text)) == set(tables.TABLES)
    assert tables.render(text) == text, "run `python bench/tables.py` (or fix the results)"
    edited = text.replace("| 16 |", "| 17 |", 1)
    assert edited != text and tables.render(edited) == text   # a retyped figure is caught


def test_the_readme_is_short_and_its_two_setup_commands_keep_their_meaning():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 150
    first_block = re.search(r"```sh\n(.*?)```", text, re.DOTALL).group(1).splitlines()
    commands = [line.split("#")[0].strip() for line in first_block[:2]]
    assert commands == ["pip install -e . && python evaluate.py --ckpt default",
                        "pip install -e '.[test]' && python -m pytest"]
