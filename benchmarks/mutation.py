"""Mutation testing of ``cbc_master/`` with mutmut 3 (issue 14). Not run in CI: it lives in benchmarks/.

    python benchmarks/mutation.py                      # fresh clone in /tmp/shimmy-mutation, full run
    python benchmarks/mutation.py --keep               # reuse the clone and mutmut's cache (incremental)
    python benchmarks/mutation.py --keep NAME ...      # re-test only these mutants
    python benchmarks/mutation.py --report-only        # print the ratio of the last run
    python benchmarks/mutation.py --include-reporting  # also mutate plots.py and study.py (see below)
    python benchmarks/mutation.py --without-survivor-tests   # the selection before tests/test_mutation_survivors.py
    python benchmarks/mutation.py --sample 500 --seed 1      # a uniform random sample of the mutants (see below)
    python benchmarks/mutation.py --keep --sample 500 --seed 1   # the same sample: re-test what is not killed yet
    python benchmarks/mutation.py --plant --clone /tmp/plant-mut --sample 60   # the plant package instead

What it does, in a clone of the committed state (never in the working tree):

1. ``git clone`` the repository into --clone (``--keep``: reuse it), append a ``[tool.mutmut]``
   section to the clone's pyproject.toml;
2. create the clone's ``mutants/`` folder *before* mutmut starts and run mutmut with
   ``PYTHONPATH=<clone>/mutants``. Both matter: the package is installed in editable mode, so
   without the PYTHONPATH entry ``import cbc_master`` (and every ``python -m cbc_master.cli`` a test
   starts) can resolve to the original sources; and a sys.path entry that does not exist yet when
   Python starts is cached as "no finder" for the life of the process, so mutants/ must exist first;
3. ``python -m mutmut run --max-children N``;
4. read ``mutmut results --all true`` and print the kill ratio

       killed / (killed + survived + no tests),   timeouts (and segfaults) counted as killed

   with timeouts, "no tests" (mutants in code that no selected test reaches in-process) and
   survivors listed separately, per file, before and after excluding the reporting modules.

Known hang: mutmut forks each mutant's test process from a parent that has run the tests once, and
until session 9 that parent still held the shared worker pool (cbc_master.service._POOLS): a forked
child that submits to it waits for ever (the pool's threads are not forked), with 0 s of CPU. 20 of
a sample of 200 in session 6, 16 in session 9's seed 9. Since then tests/conftest.py closes the pools
at the end of every pytest session (service.close_pools), so the parent forks none (checked: pytest
in-process, then fork and a pool test in the child: hung for 60 s before, passes in 2 s after). The
guard stays: this script kills a test process that has used under a CPU second after 45 s and
started nothing, re-tests each such mutant in a fresh pytest process (no fork; MUTANT_UNDER_TEST set
before Python starts, so worker processes run the mutant too) on the tests mutmut maps to its
function and their fixture-sharing ones, and reports that verdict (--keep keeps the earlier ones,
in mutation-hung.json of the clone). Of session 6's 20: 7 killed, 13 survived (mutmut's 'segfault'
would have counted all 20 killed).
A second kind (session 7: two ``run_chains`` mutants): the test computes for a while, then waits for
ever on a thread the mutant killed. The script also kills a test process whose process tree has used
no CPU for 180 s, and re-tests it the same way; a fresh process that stalls too is a 'timeout' (killed,
as mutmut counts its own timeouts: the mutant is detected, the run would never finish).

mutmut's map misses tests that share a fixture: it maps a mutant to the tests during which its
function ran, and a module-scoped fixture (a whole trace, a reference run) runs once, in the setup of
the first test that uses it, so the module's other tests on that fixture never run against the
mutant (session 8: `trace(... stiff or 0)` -> `stiff and 0` "survived" although the suite fails on it).
So each of mutmut's survivors is re-tested in a fresh process on the tests of the same files that share
a module-scoped fixture with its mapped ones (collected once, mutation-fixtures.json; verdicts in
mutation-confirmed.json); the report gives the count before and after. The sample stays the same.

Careful with --keep after editing tests: mutmut 3.10 then forgets the results of every mutant the
changed tests reach, killed ones included, so a kept sample must be re-tested whole.

Cost (2 cores, mutmut 3.10, commit a2f5f99): generating the 5071 mutants ~75 s, stats and clean run
~4 min, then ~60-150 mutants/min while the cheap ones last; after 28 min 3581 were done and the rest
(the FMU-path functions, several seconds of simulation per mutant) would have taken well over the
40 minutes aimed at, so a complete run is a job of 1-2 hours. Re-test chosen mutants with --keep NAME ...
A sample of 200 at 2c24a1e (session 10, seed 11, --max-children 2): generation, stats and clean run
~19 min, the 200 mutants 69 min (the last 16, of measure.py and evaluation.py, ~25 min), the
fixture-sharing re-test of its 20 survivors ~16 min: about 1 h 45 min in all.

Test selection: a FAST subset (each test at most a few seconds): TESTS below, plus
tests/test_mutation_survivors.py and every tests/test_mutants_*.py, copied from the working tree
given by --tests-from (default --source), so they need not be committed. Adding or removing such a
file changes the selection and mutmut then starts from scratch; editing one only re-tests the
survivors of the functions its tests reach (mutmut 3.10 hashes the test files). Left out on purpose:
the slow FMU runs (kill -9 and resume, parallel = serial, Dask, the tyre smoke run, the known-answer
sweep, the unbiased-corrector studies, kill at random moments), each tens of seconds per mutant.
Tests that start ``python -m cbc_master.cli`` in a subprocess do run the mutant (mutmut hands it on
through MUTANT_UNDER_TEST, and PYTHONPATH points at mutants/), but mutmut maps mutants to tests by
in-process calls only, so such tests are never picked for a mutant that only the subprocess reaches.

Sampling (--sample N): a complete run is hours (the FMU-path mutants cost seconds of simulation each,
a survivor the whole set of tests that reach it). --sample N generates every mutant, draws N of them
uniformly at random (seeded, --seed) and tests only those; the kill ratio of the sample estimates the
whole one, printed with its 95 % Wilson interval. mutmut orders the mutants it runs by expected cost,
so only a sample run to the end is a uniform sample: the script says so when some were not checked.

Excluded from mutation unless --include-reporting: ``cbc_master/plots.py`` (matplotlib figures, no
test asserts on a figure), ``cbc_master/study.py``, ``cbc_master/noise_study.py`` and
``cbc_master/study_common.py`` (the whole-paper study, the noisy-rig study and the helpers they share,
reached only by tests/test_reproduce.py and an end-to-end noise-study test, minutes per run).
Mutating them adds ~1800 mutants the fast subset cannot kill.

The plant (--plant): the same on the plant package ``fmu_src/tyre_caster`` (physics, kernel, linear
analysis, CLI), on the tests that call it in-process (PLANT_TESTS: physics against closed forms, the
linear analysis two ways, the FMU slave against the in-process plant, the FMI status rules). mutmut 3 mutates only packages at the top of the tree, so the clone gets
a copy of the package there; tests that run the plant in a subprocess or inside a built FMU do not run
the mutant (the CLI is tested in-process for that reason).
"""
from __future__ import annotations

import argparse
import collections
import json
import math
import os
import random
import re
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REPORTING = ["cbc_master/plots.py", "cbc_master/study.py", "cbc_master/study_common.py", "cbc_master/noise_study.py"]

SLOW = [  # deselected from the files below (seconds each, under mutmut's trampolines tens of seconds)
    "tests/test_cbc_master.py::test_killed_run_resumes_to_the_same_branch",
    "tests/test_cbc_master.py::test_parallel_and_serial_runs_give_identical_branches",
    "tests/test_cbc_master.py::test_dask_cluster_gives_the_same_results_as_serial",
    "tests/test_cbc_master.py::test_smoke_tyre_fmu_has_an_unstable_orbit_below_the_critical_speed",
    "tests/test_run_safety.py::test_kill_at_random_moments_then_resume_equals_the_uninterrupted_run",
    # timing-dependent under mutmut's stats run (the first run may end before the second starts)
    "tests/test_run_safety.py::test_two_runs_into_one_folder_the_second_refuses_at_once",
    "tests/test_run_safety.py::test_workers_die_with_their_parent",
    "tests/test_noisy_rig.py::test_noisy_branch_is_deterministic_and_agrees_with_the_reference_within_its_uncertainty",
    "tests/test_noisy_rig.py::test_noisy_run_killed_and_resumed_equals_the_uninterrupted_one",
]
# fail in any clone, mutant or not: shimmy_fmu and tyre_caster (the packages of fmu_src/) resolve
# through the editable install to the working tree's fmu_src/, not the clone's, which these assert
CLONE_FAILS = [
    "tests/test_rig_file.py::test_the_tyre_rig_builds_into_the_checkouts_build_folder",
    "tests/test_rig_file.py::test_placeholders_expand_and_unknown_ones_are_refused",
    "tests/test_rig_file.py::test_reproduce_defaults_to_the_packaged_tyre_rig_file",
]
TESTS = [
    "tests/test_certificate.py",
    "tests/test_correctors_fake.py",
    "tests/test_continuation_folds.py",   # the fold, corner and stiff paths on the averaged plant (~1 s)
    "tests/test_rig_file.py",
    "tests/test_properties.py",
    "tests/test_cbc_master.py",
    "tests/test_run_safety.py",
    "tests/test_rig_emulator.py",
    "tests/test_noisy_rig.py",
    # the known-answer plant's sweep (reaches the fold bisection) and orbits; its whole traces are minutes
    "tests/test_cbc_known_answer.py::test_sweep_brackets_the_fold",
    "tests/test_cbc_known_answer.py::test_each_sweep_point_carries_the_cost_of_its_own_runs",
    "tests/test_cbc_known_answer.py::test_unstable_orbits_match_shooting",
    # a whole trace through a fold (reaches the fold tip), C plant, tunable parameter: ~13 s
    "tests/test_cbc_c_oscillator.py::test_unstable_branch_and_fold_match_shooting[tunable]",
    "tests/test_docs_references.py::test_the_command_line_reference_is_the_parsers",
    # how the workers are shared (capacity, prefetch, cold-start kicks): seconds each
    "tests/test_scheduling.py::test_chains_held_to_a_capacity_never_run_more_at_once",
    "tests/test_scheduling.py::test_a_prefetched_evaluation_is_the_one_evaluate_returns_counted_once",
    "tests/test_scheduling.py::test_prefetch_without_a_pool_does_nothing",
    "tests/test_scheduling.py::test_sweep_chains_visit_every_grid_point_once_down_chains_first",
    "tests/test_scheduling.py::test_a_kick_is_a_cold_start_journaled_and_replayed_even_when_it_begins_a_chain",
]
# --plant: the plant package (fmu_src/tyre_caster), on the tests that call it in-process
PLANT = "tyre_caster"
PLANT_TESTS = [
    "tests/test_plant_physics.py",
    "tests/test_plant_dynamics.py",
    "tests/test_plant_sliding_merge.py",
    "tests/test_fmu.py",          # the slave (shimmy_tyrecaster_slave) drives the plant in-process
    "tests/test_fmu_status.py",
]
PLANT_SLOW: list[str] = []  # (the slowest, the fold's convergence, 31 s, is the only test of tyre_caster.fold)
SURVIVOR_TESTS = "tests/test_mutation_survivors.py"  # tests written against the survivors of the first run
MUTANT_TESTS = "tests/test_mutants_*.py"  # per-module tests written against later survivors (all of them, sorted)


def survivor_test_files(tree: Path) -> list[str]:
    """The survivor-test files present in ``tree``: SURVIVOR_TESTS and every MUTANT_TESTS match, sorted."""
    files = [SURVIVOR_TESTS] if (tree / SURVIVOR_TESTS).exists() else []
    return files + sorted(str(p.relative_to(tree)) for p in tree.glob(MUTANT_TESTS))


def toml_list(xs: list[str]) -> str:
    return "[" + ", ".join(f'"{x}"' for x in xs) + "]"


def mutmut_config(include_reporting: bool, survivor_tests: bool, clone: Path, plant: bool = False) -> str:
    if plant:
        selection = list(PLANT_TESTS)
        for t in PLANT_SLOW:
            selection += ["--deselect", t]
    else:
        selection = list(TESTS)
        if survivor_tests:
            selection += survivor_test_files(clone)
        for t in SLOW + CLONE_FAILS:
            selection += ["--deselect", t]
    return "\n".join([
        "",
        "[tool.mutmut]",
        f'source_paths = ["{PLANT if plant else "cbc_master"}/"]',
        f"do_not_mutate = {toml_list([] if include_reporting or plant else REPORTING)}",
        'also_copy = ["build_fmu.py", "docs/", "fmu_src/"]',
        # deterministic hypothesis examples, so a verdict does not depend on the draw
        'pytest_add_cli_args = ["-p", "no:cacheprovider", "--hypothesis-seed=0"]',
        f"pytest_add_cli_args_test_selection = {toml_list(selection)}",
        "",
    ])


def setup_clone(clone: Path, source: Path, keep: bool, include_reporting: bool, survivor_tests: bool,
                commit: str | None = None, tests_from: Path | None = None, plant: bool = False) -> None:
    if clone.exists() and not keep:
        shutil.rmtree(clone)
    if not clone.exists():
        subprocess.run(["git", "clone", "-q", str(source), str(clone)], check=True)
        if commit:
            subprocess.run(["git", "-C", str(clone), "checkout", "-q", commit], check=True)
    if survivor_tests:  # may not be committed yet: take the working copies (of --tests-from, default --source)
        tree = tests_from or source
        for f in survivor_test_files(tree):
            shutil.copy2(tree / f, clone / f)
    if plant:  # mutmut 3 mutates only packages at the top of the tree: a copy of fmu_src/tyre_caster there,
        # which PYTHONPATH=mutants/ then puts before the editable install's (fmu_src/ stays for the FMU build)
        shutil.copytree(clone / "fmu_src" / PLANT, clone / PLANT, dirs_exist_ok=True,
                        ignore=shutil.ignore_patterns("__pycache__"))
    py = clone / "pyproject.toml"
    text = py.read_text()
    text = text.split("\n[tool.mutmut]")[0].rstrip("\n") + "\n"
    py.write_text(text + mutmut_config(include_reporting, survivor_tests, clone, plant))
    (clone / "mutants").mkdir(exist_ok=True)  # must exist before Python starts (see the docstring)


def env_for(clone: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str((clone / "mutants").resolve())
    env.pop("MUTANT_UNDER_TEST", None)
    return env


def results(clone: Path) -> dict[str, str]:
    out = subprocess.run([sys.executable, "-m", "mutmut", "results", "--all", "true"], cwd=clone,
                         env=env_for(clone), capture_output=True, text=True, check=True).stdout
    res = {}
    for line in out.splitlines():
        m = re.match(r"\s+(\S+__mutmut_\d+): (.+)$", line)
        if m:
            res[m.group(1)] = m.group(2).strip()
    return res


KILLED = {"killed", "timeout", "segfault", "caught by type check"}


def report(res: dict[str, str], excluded_modules: tuple[str, ...] = ()) -> dict:
    by_file: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for name, status in res.items():
        module = name.split(".x")[0] if ".x" in name else name.rsplit(".", 1)[0]
        by_file[module][status] += 1
    total = collections.Counter()
    print(f"{'module':32s} {'killed':>7s} {'timeout':>7s} {'survived':>8s} {'no tests':>8s} {'other':>6s}"
          f" {'ratio':>7s}   (other: not checked yet; left out of the ratio)")
    for module in sorted(by_file):
        c = by_file[module]
        if module in excluded_modules:
            continue
        total += c
        print(line(module, c))
    print(line("TOTAL", total))
    return total


def line(name: str, c: collections.Counter) -> str:
    killed = sum(c[s] for s in KILLED)
    survived, none = c["survived"], c["no tests"]
    other = sum(v for s, v in c.items() if s not in KILLED | {"survived", "no tests"})
    denom = killed + survived + none
    ratio = f"{100 * killed / denom:6.1f}%" if denom else "   -  "
    return f"{name:32s} {killed - c['timeout']:7d} {c['timeout']:7d} {survived:8d} {none:8d} {other:6d} {ratio:>7s}"


def all_mutant_names(clone: Path) -> list[str]:
    """Every generated mutant's name, read from mutmut's per-file metadata in ``mutants/``."""
    names = []
    for meta in sorted((clone / "mutants").rglob("*.py.meta")):
        names += json.loads(meta.read_text())["exit_code_by_key"]
    return sorted(names)


def generate_only(clone: Path) -> None:
    """Generate the mutants and collect mutmut's test statistics without testing any mutant.

    mutmut 3.10 has no such command: a run filtered to a name that matches nothing does exactly that
    and then stops at its "nothing matches" assertion, which is expected here."""
    subprocess.run([sys.executable, "-m", "mutmut", "run", "--max-children", "1", "__no_such_mutant__"],
                   cwd=clone, env=env_for(clone), capture_output=True, text=True)


HUNG_FILE = "mutation-hung.json"   # mutants whose forked test process hung, and their fresh-process verdict
CONFIRMED_FILE = "mutation-confirmed.json"  # mutmut's survivors re-tested with their fixture-sharing tests
FIXTURE_PLUGIN = "mutation_fixture_map"  # written into the clone's mutants/, loaded by pytest -p

_PLUGIN_SOURCE = '''"""Collect only: for each test, its module-scoped fixtures (benchmarks/mutation.py)."""
import json
import os


def pytest_collection_modifyitems(session, config, items):
    out = {}
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        defs = info.name2fixturedefs.items() if info is not None else ()
        out[item.nodeid] = sorted(n for n, d in defs if d and str(d[-1].scope).split(".")[-1].lower() == "module")
    with open(os.environ["MUTATION_FIXTURE_MAP"], "w") as f:
        json.dump(out, f)
'''


def module_fixture_map(clone: Path) -> dict[str, list[str]]:
    """test id -> its module-scoped fixtures, by collecting the selection in the clone (cached).

    Why: mutmut maps a mutant to the tests during which its function ran, and a module-scoped
    fixture runs once, in the setup of the first test that uses it: the other tests of the module
    that assert on the same fixture (a whole trace, say) are never run against the mutant."""
    cache = clone / "mutation-fixtures.json"
    if cache.exists():
        return json.loads(cache.read_text())
    cfg = tomllib.loads((clone / "pyproject.toml").read_text())["tool"]["mutmut"]
    (clone / "mutants" / f"{FIXTURE_PLUGIN}.py").write_text(_PLUGIN_SOURCE)
    env = dict(env_for(clone), MUTATION_FIXTURE_MAP=str(cache))
    subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", FIXTURE_PLUGIN,
                    *cfg["pytest_add_cli_args"], *cfg["pytest_add_cli_args_test_selection"]],
                   cwd=clone / "mutants", env=env, capture_output=True, text=True, check=True)
    return json.loads(cache.read_text())


def tests_for(name: str, stats: dict, fixtures: dict[str, list[str]]) -> tuple[list[str], list[str]]:
    """(the tests mutmut maps to the mutant's function, the other tests of the same files that share a
    module-scoped fixture with one of them), each fastest first."""
    mapped = set(stats["tests_by_mangled_function_name"].get(name.rsplit("__mutmut_", 1)[0], []))
    shared = {(t.split("::")[0], f) for t in mapped for f in fixtures.get(t, [])}
    extra = {t for t, fs in fixtures.items() if t not in mapped and t in stats["duration_by_test"]
             and any((t.split("::")[0], f) in shared for f in fs)}
    # file by file (a module's fixtures are made once, not again each time another module's test ran
    # between two of its own), the fastest file first, the fastest test first within it
    def order(ts):
        files = {}
        for t in ts:
            f = t.split("::")[0]
            files[f] = files.get(f, 0.0) + stats["duration_by_test"].get(t, 0.0)
        return sorted(ts, key=lambda t: (files[t.split("::")[0]], t.split("::")[0], stats["duration_by_test"].get(t, 0.0)))
    return order(mapped), order(extra)


def confirm_survivors(clone: Path, res: dict[str, str], processes: int = 2) -> dict[str, str]:
    """Re-test each of mutmut's survivors in a fresh process on the tests that share a module-scoped
    fixture with its mapped ones (:func:`module_fixture_map`): 'killed' if one fails. `processes`
    at once; kept in CONFIRMED_FILE (re-used for mutants already confirmed)."""
    from concurrent.futures import ThreadPoolExecutor

    path = clone / CONFIRMED_FILE
    done = json.loads(path.read_text()) if path.exists() else {}
    stats = json.loads((clone / "mutants" / "mutmut-stats.json").read_text())
    fixtures = module_fixture_map(clone)
    cfg = tomllib.loads((clone / "pyproject.toml").read_text())["tool"]["mutmut"]

    def confirm(name: str) -> None:
        _, extra = tests_for(name, stats, fixtures)
        if extra:
            done[name] = run_mutant(clone, cfg, name, extra)
            print(f"  fixture-sharing tests ({len(extra)}): {done[name]:8s} {name}", flush=True)
        else:
            done[name] = "survived"
        path.write_text(json.dumps(done, indent=1, sort_keys=True))

    with ThreadPoolExecutor(processes) as pool:
        list(pool.map(confirm, sorted(n for n, st in res.items() if st == "survived" and n not in done)))
    return done


def process_table() -> dict[str, tuple[str, int, int, str]]:
    """pid -> (parent pid, seconds since start, CPU seconds, command line), from ``ps``."""
    ps = subprocess.run(["ps", "-eo", "pid=,ppid=,etimes=,times=,args="], capture_output=True, text=True).stdout
    rows = [line.split(None, 4) for line in ps.splitlines() if len(line.split(None, 4)) == 5]
    return {pid: (ppid, int(elapsed), int(cpu), cmd) for pid, ppid, elapsed, cpu, cmd in rows}


def tree_cpu(table: dict[str, tuple[str, int, int, str]], root: str) -> tuple[int, frozenset[str]]:
    """CPU seconds of ``root`` and its live descendants, and their pids: a tree whose pair stays the
    same for minutes runs nothing (waiting on a lock, a queue or a thread that died)."""
    children: dict[str, list[str]] = collections.defaultdict(list)
    for pid, (ppid, *_rest) in table.items():
        children[ppid].append(pid)
    seen, todo = set(), [root]
    while todo:
        pid = todo.pop()
        if pid in table and pid not in seen:
            seen.add(pid)
            todo += children[pid]
    return sum(table[p][2] for p in seen), frozenset(seen)


class StallGuard:
    """Tells when a process tree has stopped working: its CPU seconds and live pids unchanged for
    `stall_after` wall seconds. Why: a mutant can make a test wait for ever after it has computed
    for a while (a thread that died on the mutant while the main thread waits on its queue), and
    mutmut's limit is on CPU seconds, so it would wait with it."""

    def __init__(self, stall_after: float):
        self.stall_after = stall_after
        self.last: dict[str, tuple[tuple[int, frozenset[str]], float]] = {}

    def stalled(self, table: dict[str, tuple[str, int, int, str]], pid: str, now: float) -> bool:
        state = tree_cpu(table, pid)
        seen = self.last.get(pid)
        if seen is None or seen[0] != state:
            self.last[pid] = (state, now)
            return False
        return now - seen[1] > self.stall_after


def kill_hung_children(run: subprocess.Popen, idle_after: float = 45.0, stall_after: float = 180.0) -> list[str]:
    """While mutmut runs: kill each forked test process ("mutmut: NAME") that hangs, i.e. that
    either has used less than a CPU second after `idle_after` s and started nothing (the fork +
    worker-pool hang: such a child never runs a test, mutmut would wait for ever, and counts a killed
    one as 'segfault', i.e. killed), or whose process tree has stopped using CPU for `stall_after` s
    (:class:`StallGuard`). Returns the names killed, for :func:`retest_in_fresh_processes`."""
    hung: list[str] = []
    guard = StallGuard(stall_after)
    while run.poll() is None:
        table = process_table()
        parents = {ppid for ppid, *_rest in table.values()}
        now = time.monotonic()
        for pid, (_, elapsed, cpu, cmd) in table.items():
            if not cmd.startswith("mutmut: "):
                continue
            fork_hang = elapsed > idle_after and cpu < 1 and pid not in parents
            if fork_hang or guard.stalled(table, pid, now):
                hung.append(cmd.split()[1])
                subprocess.run(["kill", "-9", *tree_cpu(table, pid)[1]])
        time.sleep(10)
    return hung


def retest_in_fresh_processes(clone: Path, names: list[str]) -> dict[str, str]:
    """Each mutant in a fresh pytest process (no fork), on the tests mutmut maps to its function and
    those that share their module-scoped fixtures (:func:`tests_for`, -x): 'killed' if one fails,
    'survived' if all pass, 'no tests' if none reach it."""
    cfg = tomllib.loads((clone / "pyproject.toml").read_text())["tool"]["mutmut"]
    stats = json.loads((clone / "mutants" / "mutmut-stats.json").read_text())
    fixtures = module_fixture_map(clone) if names else {}
    verdicts = {}
    for name in names:
        mapped, extra = tests_for(name, stats, fixtures)
        tests = mapped + extra
        if not tests:
            verdicts[name] = "no tests"
            continue
        verdicts[name] = run_mutant(clone, cfg, name, tests)
        print(f"  fresh process: {verdicts[name]:8s} {name}", flush=True)
    return verdicts


def run_mutant(clone: Path, cfg: dict, name: str, tests: list[str]) -> str:
    """One mutant's `tests` in a fresh pytest process in the clone (-x; MUTANT_UNDER_TEST set before
    Python starts, so worker processes run the mutant too), guarded by :func:`run_guarded`."""
    return run_guarded([sys.executable, "-m", "pytest", "-x", "-q", *cfg["pytest_add_cli_args"], *tests],
                       cwd=clone / "mutants", env=dict(env_for(clone), MUTANT_UNDER_TEST=name))


def run_guarded(cmd: list[str], cwd: Path, env: dict[str, str], stall_after: float = 180.0,
                limit: float = 1800.0) -> str:
    """Run one mutant's tests: 'killed' if they fail, 'survived' if they pass, 'timeout' if the process
    tree stalls (:class:`StallGuard`) or outlasts `limit` s; a stall that the mutant causes is a
    detection, as mutmut counts its own timeouts."""
    with open(os.devnull, "w") as devnull:
        proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=devnull, stderr=devnull)
        guard, t0 = StallGuard(stall_after), time.monotonic()
        while proc.poll() is None:
            time.sleep(5)
            now = time.monotonic()
            table = process_table()
            if now - t0 > limit or guard.stalled(table, str(proc.pid), now):
                subprocess.run(["kill", "-9", *tree_cpu(table, str(proc.pid))[1]])
                proc.wait()
                return "timeout"
    return "killed" if proc.returncode else "survived"


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion k/n (good also near 0 and 1, unlike the normal one)."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (centre - half, centre + half)


MUTMUT = "3.10.0"  # the version this script's calls and its reading of the results are written for


def check_mutmut_version(ap: argparse.ArgumentParser) -> None:
    """Older mutmut 3 releases read another config section and find nothing to mutate (a traceback
    deep in mutmut), so refuse up front and say what to install."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        have = version("mutmut")
    except PackageNotFoundError:
        ap.error(f"mutmut is not installed: pip install 'mutmut=={MUTMUT}'")
    if have != MUTMUT:
        ap.error(f"mutmut {have} is installed, this script needs {MUTMUT}: pip install 'mutmut=={MUTMUT}'")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mutants", nargs="*",
                    help="test only these mutant names (with --keep: re-test them in the existing clone)")
    ap.add_argument("--clone", type=Path, default=Path("/tmp/shimmy-mutation"))
    ap.add_argument("--source", type=Path, default=ROOT, help="git repository to clone (default: this one)")
    ap.add_argument("--commit", help="check this commit out in the clone (default: the source's HEAD)")
    ap.add_argument("--keep", action="store_true", help="reuse the clone and mutmut's cache")
    ap.add_argument("--max-children", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--include-reporting", action="store_true", help="also mutate plots.py and study.py")
    ap.add_argument("--without-survivor-tests", action="store_true",
                    help=f"leave {SURVIVOR_TESTS} out of the selection (the 'before' ratio)")
    ap.add_argument("--tests-from", type=Path,
                    help=f"copy {SURVIVOR_TESTS} and {MUTANT_TESTS} from this working tree into the clone"
                         " (default: --source); the rest of the clone stays at the commit")
    ap.add_argument("--plant", action="store_true",
                    help=f"mutate the plant package ({PLANT}, fmu_src/{PLANT}) instead of cbc_master/, on its tests")
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--confirm", action="store_true",
                    help="with --report-only: re-test the survivors on their fixture-sharing tests first")
    ap.add_argument("--sample", type=int, metavar="N",
                    help="test a uniform random sample of N mutants (see the docstring); with --report-only,"
                         " report the sample drawn by the last --sample run")
    ap.add_argument("--seed", type=int, default=1, help="seed of the --sample draw")
    args = ap.parse_args(argv)
    clone = args.clone.resolve()
    sample_file = clone / "mutation-sample.json"
    if args.sample is not None and args.sample < 1:
        ap.error(f"--sample must be a positive number of mutants, got {args.sample}")
    if not args.report_only:
        check_mutmut_version(ap)
        setup_clone(clone, args.source, args.keep, args.include_reporting, not args.without_survivor_tests,
                    args.commit, args.tests_from, args.plant)
        t0 = time.perf_counter()
        names = list(args.mutants)
        drawn = json.loads(sample_file.read_text()) if args.keep and sample_file.exists() else None
        if args.sample and drawn and (drawn["seed"], len(drawn["sample"])) == (args.seed, args.sample):
            # the same sample again (--keep): only what is not killed yet (unchecked, survived, no tests),
            # e.g. after new tests were written against the survivors
            done = results(clone)
            names = [n for n in drawn["sample"] if done.get(n) not in KILLED]
            print(f"sample of {len(drawn['sample'])} kept: re-testing the {len(names)} not killed yet")
        elif args.sample:
            generate_only(clone)
            population = all_mutant_names(clone)
            names = sorted(random.Random(args.seed).sample(population, min(args.sample, len(population))))
            sample_file.write_text(json.dumps({"seed": args.seed, "population": len(population),
                                               "sample": names}, indent=1))
            print(f"sample: {len(names)} of {len(population)} mutants, seed {args.seed} ({sample_file})")
        run = subprocess.Popen([sys.executable, "-m", "mutmut", "run", "--max-children", str(args.max_children),
                                *names], cwd=clone, env=env_for(clone))
        hung = kill_hung_children(run)
        print(f"\nmutmut run: {time.perf_counter() - t0:.0f} s wall; {len(hung)} forked test processes hung "
              "and were killed: re-testing them in fresh processes")
        verdicts = retest_in_fresh_processes(clone, hung)
        earlier = json.loads((clone / HUNG_FILE).read_text()) if args.keep and (clone / HUNG_FILE).exists() else {}
        (clone / HUNG_FILE).write_text(json.dumps({**earlier, **verdicts}, indent=1))
    res = results(clone)
    if (clone / HUNG_FILE).exists():  # mutmut says 'segfault' (killed) for these: the fresh process decides
        res.update({n: v for n, v in json.loads((clone / HUNG_FILE).read_text()).items() if n in res})
    if args.sample:
        res = {n: res.get(n, "not checked") for n in json.loads(sample_file.read_text())["sample"]}
    raw = collections.Counter(res.values())
    if not args.report_only or args.confirm:
        print("\nmutmut's survivors on the tests that share their mapped tests' module-scoped fixtures:")
        confirm_survivors(clone, res, args.max_children)
    if (clone / CONFIRMED_FILE).exists():
        res.update({n: v for n, v in json.loads((clone / CONFIRMED_FILE).read_text()).items() if n in res})
        print(f"mutmut alone: {raw['survived']} survived; with the fixture-sharing tests: "
              f"{sum(v == 'survived' for v in res.values())}")
    if args.sample:
        drawn = json.loads(sample_file.read_text())
        res = {n: res.get(n, "not checked") for n in drawn["sample"]}
        checked = [s for s in res.values() if s in KILLED | {"survived", "no tests"}]
        k = sum(s in KILLED for s in checked)
        lo, hi = wilson(k, len(checked))
        print(f"\nsample of {len(res)} of {drawn['population']} mutants (seed {drawn['seed']}): "
              f"{k} of {len(checked)} checked killed = {100 * k / max(len(checked), 1):.1f} %, "
              f"95 % interval {100 * lo:.1f}-{100 * hi:.1f} %")
        if len(checked) < len(res):
            print(f"  {len(res) - len(checked)} of the sample not checked: NOT a uniform sample yet "
                  "(mutmut runs the cheap mutants first)")
    print("\nkill ratio = killed / (killed + survived + no tests); timeouts count as killed\n")
    report(res)
    if args.include_reporting:
        print("\nwithout the reporting modules (plots.py, study.py):\n")
        report(res, excluded_modules=tuple(m[:-3].replace("/", ".") for m in REPORTING))
    survivors = sorted(n for n, s in res.items() if s not in KILLED)
    print(f"\n{len(survivors)} not killed (survived / no tests / other); `mutmut show NAME` in {clone}:")
    for n in survivors:
        print(f"  {res[n]:10s} {n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
