"""The examples in the public docstrings run as doctests, and every code citation of docs/model.md resolves."""

import doctest
import importlib
import pkgutil
import re
from pathlib import Path

import pytest

import gsljax

ROOT = Path(__file__).resolve().parents[1]
MODULES = sorted(m.name for m in pkgutil.walk_packages(gsljax.__path__, "gsljax."))


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    for test in finder.find(module, name):
        runner.run(test)
    res = runner.summarize(verbose=False)
    assert res.failed == 0, f"{res.failed} of {res.attempted} doctest examples failed in {name}"


def test_every_model_doc_citation_points_at_a_section():
    """Code, configs and docs cite ``docs/model.md §N``; each section they cite exists, and nothing cites the
    retired ``MODEL.md`` outside the repository."""
    text = (ROOT / "docs" / "model.md").read_text()
    sections = set(re.findall(r"^## (\d+)\.", text, re.M)) | set(re.findall(r"\*\*(\d+[a-z])\.", text))
    files = [p for d in ("gsljax", "configs", "tests", "benchmarks", "docs") for p in (ROOT / d).rglob("*.*")]
    files = [
        p for p in files + [ROOT / "README.md"] if p.suffix in (".py", ".yaml", ".md") and p.name != "test_docs.py"
    ]
    cited = 0
    for path in files:
        body = path.read_text()
        assert "MODEL.md" not in body, f"{path} cites MODEL.md, which is not in the repository"
        for sec in re.findall(r"docs/model\.md §(\d+[a-z]?)", body):
            assert sec in sections, f"{path}: docs/model.md §{sec} does not exist"
            cited += 1
    assert cited >= 10


def _imported_gsljax_modules(path: Path) -> set[str]:
    """The ``gsljax.X`` packages and flat modules a file imports anywhere (top level or inside functions)."""
    import ast

    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "gsljax":
            if node.module == "gsljax":
                found |= {f"gsljax.{a.name}" for a in node.names}
            else:
                found.add(".".join(node.module.split(".")[:2]))
        elif isinstance(node, ast.Import):
            found |= {".".join(a.name.split(".")[:2]) for a in node.names if a.name.startswith("gsljax.")}
    return found


def _layers() -> dict[str, int]:
    """docs/architecture.md's layer table: ``gsljax.X`` -> its row."""
    text = (ROOT / "docs" / "architecture.md").read_text()
    lines = text[text.index("| layer | modules |") :].splitlines()[2:]
    rows = [re.findall(r"`(gsljax\.\w+)`", line.split("|")[2]) for line in lines if line.startswith("|")]
    return {m: i for i, row in enumerate(rows) for m in row}


def test_modules_import_only_those_above_them_in_the_architecture_table():
    """docs/architecture.md: data flows one way; each package or flat module imports only those of its own
    row or above it in the layer table, lazily or not, and every one of them is in the table."""
    rank = _layers()
    top = {".".join(p.relative_to(ROOT).with_suffix("").parts[:2]) for p in (ROOT / "gsljax").rglob("*.py")}
    top -= {"gsljax.__init__", "gsljax.__main__"}
    assert top == set(rank), f"in gsljax/ but not in the table: {top - set(rank)}; in the table only: {set(rank) - top}"
    checked = 0
    for path in sorted((ROOT / "gsljax").rglob("*.py")):
        module = ".".join(path.relative_to(ROOT).with_suffix("").parts[:2])
        if module in ("gsljax.__init__", "gsljax.__main__"):
            continue
        for other in _imported_gsljax_modules(path) - {module}:
            assert other in rank, f"{path} imports {other}, which is missing from docs/architecture.md's table"
            assert rank[other] <= rank[module], f"{path} imports {other}, a layer above {module}"
            checked += 1
    assert checked >= 30


def test_entries_are_thin():
    """The names users type (the table's last row) are thin modules over the package that does the work: they
    import from it and define nothing of their own."""
    import ast

    rank = _layers()
    entries = [m for m, r in rank.items() if r == max(rank.values())]
    assert {"gsljax.train", "gsljax.evaluate", "gsljax.mission", "gsljax.gym"} <= set(entries)
    for name in entries:
        tree = ast.parse((ROOT / "gsljax" / f"{name.split('.')[1]}.py").read_text())
        defined = [n for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))]
        assert not defined, f"{name} defines {[n.name for n in defined]}: an entry only imports its package's names"
        module = importlib.import_module(name)
        for public in module.__all__:  # each a name of the package below (a constant such as ENV_ID aside)
            value = getattr(module, public)
            assert isinstance(value, str) or value.__module__ != name, f"{name}.{public} is the entry's own"


GUIDES = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), re.S)


def _commands(path: Path) -> list[list[str]]:
    """The shell commands of a Markdown file's bash blocks, as argument lists (continuations joined, comments
    dropped, ``&&`` and ``;`` split)."""
    import shlex

    out = []
    for block in re.findall(r"```bash\n(.*?)```", path.read_text(), re.S):
        for line in block.replace("\\\n", " ").splitlines():
            tokens = shlex.split(line, comments=True)
            cmd = []
            for tok in tokens + ["&&"]:
                if tok in ("&&", ";"):
                    if cmd:
                        out.append(cmd)
                    cmd = []
                else:
                    cmd.append(tok)
    return out


def test_every_documented_command_names_a_real_cli_and_its_options(capsys):
    """Each ``python -m gsljax...`` command in the README and the guides names a module with a CLI, and every
    ``--option`` it uses is one that CLI's ``--help`` lists; each ``python benchmarks/X.py`` exists."""
    checked = 0
    helps: dict[str, str] = {}
    for path in GUIDES:
        for cmd in _commands(path):
            if cmd[:2] == ["python", "-m"] and cmd[2].startswith("gsljax"):
                name = cmd[2]
                if name not in helps:
                    module = importlib.import_module(name if name != "gsljax" else "gsljax.__main__")
                    with pytest.raises(SystemExit):
                        module.main(["--help"])
                    helps[name] = capsys.readouterr().out
                for opt in (tok.split("=")[0] for tok in cmd[3:] if tok.startswith("--")):
                    assert re.search(rf"(^|[\s,\[]){re.escape(opt)}\b", helps[name]), (
                        f"{path.name}: {name} has no {opt}"
                    )
                checked += 1
            elif cmd[:1] == ["python"] and cmd[1].startswith("benchmarks/"):
                assert (ROOT / cmd[1]).exists(), f"{path.name}: {cmd[1]} does not exist"
    assert checked >= 15


@pytest.mark.slow
@pytest.mark.parametrize("path", [p for p in GUIDES if _python_blocks(p)], ids=lambda p: p.name)
def test_the_guides_examples_run(path, capsys):
    """The README's and the guides' Python blocks run as written, each file's in one namespace (on the paper's
    14 x 14 grid, so in the slow tier)."""
    for code in _python_blocks(path):
        exec(compile(code, path.name, "exec"), {})
    out = capsys.readouterr().out.split()
    if path.name == "README.md":
        assert len(out) >= 2 and all(float(v) == float(v) for v in out[:2])  # the first block's numbers, not NaN


def test_the_public_paths_and_clis_users_type_stay():
    """The paths users import and the CLIs they type, whatever the packages below them (docs/architecture.md)."""
    from gsljax import Area, estimate, forward, inverse, metrics, scenario  # noqa: F401
    from gsljax.env import GasSourceEnv  # noqa: F401
    from gsljax.mission import Mission  # noqa: F401
    from gsljax.policies import make  # noqa: F401
    from gsljax.replay import estimate as replay_estimate  # noqa: F401

    for cli in ("train", "evaluate", "replay", "robot", "robustness", "plots"):
        assert callable(importlib.import_module(f"gsljax.{cli}").main), cli
    assert forward.solve and inverse.init and scenario.sample and metrics.emd
