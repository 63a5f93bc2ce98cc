"""The repository's layout rules: the product (``src/vihe``) depends on nothing around it, studies
and benchmarks run as modules (no ``sys.path`` patching), and results are named by what they are
and say inside where, when and from which commit they were recorded."""

from __future__ import annotations

import ast
import json
import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
RESULT_FOLDERS = ("benchmarks/results/", "experiments/")
# A commit hash (7+ hex digits with a letter and a digit) or a machine's name as a name part.
COMMIT = re.compile(r"^(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}$")
MACHINES = {"amx", "zen", "zen3", "zen4", "avx", "avx2", "avx512", "epyc", "xeon", "h100", "h200", "a100", "cuda"}


def tracked(*patterns: str) -> list[Path]:
    out = subprocess.run(["git", "ls-files", *patterns], cwd=REPO, capture_output=True, text=True, check=True).stdout
    return [REPO / line for line in out.splitlines()]


def result_files() -> list[Path]:
    return [
        p
        for p in tracked("benchmarks/results", "experiments")
        if p.suffix == ".json" and "/results/" in p.as_posix() and "/traces/" not in p.as_posix()
    ]


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def test_the_rules_see_the_repository():
    # Guards the tests below against passing on an empty list (a moved folder, no git).
    assert len(result_files()) > 20
    assert len(tracked("src/vihe/*.py")) > 5 and len(tracked("benchmarks/*.py")) > 5


def test_no_result_is_named_by_a_commit_or_a_machine():
    bad = []
    for path in result_files():
        parts = re.split(r"[_.\-]", path.stem.lower())
        if any(COMMIT.match(p) or p in MACHINES for p in parts):
            bad.append(path.relative_to(REPO).as_posix())
    assert not bad, f"name results by what they are; commit and machine go inside (recorded): {bad}"


def test_every_result_says_where_when_and_from_which_commit_it_was_recorded():
    missing = []
    for path in result_files():
        recorded = json.loads(path.read_text()).get("recorded", {})
        runs = json.loads(path.read_text()).get("runs")
        if isinstance(runs, list):  # one measurement on several machines: each run says its own
            ok = all({"commit", "date", "machine"} <= set(r.get("recorded", {})) for r in runs)
        else:
            ok = {"commit", "date", "machine"} <= set(recorded)
        if not ok:
            missing.append(path.relative_to(REPO).as_posix())
    assert not missing, missing


def test_result_names_are_unique_across_folders():
    # results_doc and the studies find a result by its file name, wherever it lives
    seen: dict[str, str] = {}
    clashes = []
    for path in result_files():
        rel = path.relative_to(REPO).as_posix()
        if path.name in seen:
            clashes.append((seen[path.name], rel))
        seen[path.name] = rel
    assert not clashes, clashes


@pytest.mark.parametrize("folder", ["src", "benchmarks", "experiments", "scripts", "tests"])
def test_nothing_patches_sys_path(folder):
    offenders = [
        p.relative_to(REPO).as_posix()
        for p in tracked(f"{folder}/*.py")
        if re.search(r"sys\.path\.(insert|append|extend)|sys\.path\s*[+]?=", p.read_text())
    ]
    assert not offenders, f"run as a module (python -m ...) instead: {offenders}"


def test_the_product_imports_nothing_from_around_it():
    bad = {}
    for path in tracked("src/vihe/*.py"):
        around = {m for m in imported_modules(path) if m.split(".")[0] in {"benchmarks", "experiments", "tests"}}
        if around:
            bad[path.relative_to(REPO).as_posix()] = sorted(around)
    assert not bad, bad


def test_benchmarks_experiments_and_scripts_never_import_the_tests():
    bad = {}
    for path in tracked("benchmarks/*.py", "experiments/*.py", "scripts/*.py"):
        if path.name.startswith("test_"):  # a study's own tests may share the suite's fixtures
            continue
        if any(m.split(".")[0] == "tests" for m in imported_modules(path)):
            bad[path.relative_to(REPO).as_posix()] = sorted(imported_modules(path))
    assert not bad, bad


def test_benchmarks_never_import_a_study_except_the_results_document():
    # docs/RESULTS.md gathers every study's results (and their tables), so its sections may
    bad = {}
    for path in tracked("benchmarks/*.py"):
        if "results_sections" in path.as_posix() or path.name == "results_doc.py":
            continue
        studies = {m for m in imported_modules(path) if m.split(".")[0] == "experiments"}
        if studies:
            bad[path.relative_to(REPO).as_posix()] = sorted(studies)
    assert not bad, bad
