#!/usr/bin/env python3
"""Mutation testing of hil's control, plant, nodes and summary (docs/testing.md, "Mutation testing").

Not part of CI: a tool to rerun after a big change. Everything happens in a scratch copy of a commit
(never in the work tree, which others edit):

    .venv/bin/python tools/mutation/run.py prepare /tmp/mut            # git archive HEAD, [tool.mutmut]
    .venv/bin/python tools/mutation/run.py mutmut /tmp/mut --sample 3  # mutmut run --max-children 2
    .venv/bin/python tools/mutation/run.py physics /tmp/mut --sample 1 # hil/plant/physics.py (see below)
    .venv/bin/python tools/mutation/run.py score /tmp/mut              # killed / total per module

`prepare --tests-rev REV` takes tests/ from another commit (the "before" score: today's source,
older tests). `--sample K` keeps the mutants whose name hashes to 0 mod K (deterministic; 1 = all).

mutmut 3 skips decorated functions, so it makes no mutant of the numba kernels in
hil/plant/physics.py (`@njit`). `physics` makes them itself with mutmut's own operators (the same
MutationVisitor, told not to skip `@njit`), writes each mutant into a worker's copy of the tree and
runs the same tests there in a fresh process (numba recompiles the kernel: a few seconds each).
"""

from __future__ import annotations

import argparse
import fnmatch
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
PY = ROOT / ".venv" / "bin" / "python"
MUTMUT = ROOT / ".venv" / "bin" / "mutmut"
NETNS = ROOT / "scripts" / "netns"

TARGETS = ["hil/control/*", "hil/joint_ctrl/*", "hil/plant/*", "hil/supervisor/*", "hil/dynamics_proc/*",
           "hil/sim/trace.py"]
# The fast tests that exercise these modules, cheapest first (the order a mutant's tests run in, with -x).
# Left out: the multi-process stack tests (-m "not stack", minutes each) and the tests of other modules.
TESTS = ["test_control.py", "test_joint_ctrl_velocity.py", "test_plant_closed_form.py", "test_plant_noise.py",
         "test_plant.py", "test_cli.py", "test_reference_sim.py", "test_summary_recompute.py", "test_oracle_loop.py"]
# Tests written for the holes mutation testing found: run last, so the score can tell what they add.
HOLES = ["test_mutation_holes.py"]
TESTS += HOLES
# string.wrap ("XX" + s + "XX") stays; lower/upper only repeat it (nothing here compares case-insensitively).
DISABLED = ["string.lower", "string.upper"]


BEFORE_REV = "3dcab5c"  # the last commit before issue 6's tests


def modules(work: Path) -> list[str]:
    """The target files in `work` (hil/plant/* and so on), __init__.py left out."""
    found = {p.relative_to(work).as_posix() for pat in TARGETS for p in work.glob(pat) if p.suffix == ".py"}
    return sorted(f for f in found if not f.endswith("__init__.py"))


def tests_in(work: Path) -> list[str]:
    return [f"tests/{t}" for t in TESTS if (work / "tests" / t).exists()]


def prepared(work: Path) -> dict:
    return json.loads((work / "_prepared.json").read_text())


def file_order(work: Path) -> list[str]:
    """The old test files (unchanged since BEFORE_REV) first, then the new ones, each group cheapest first."""
    old = set(prepared(work).get("old_tests", []))
    return ([t for t in TESTS if t in old] + [t for t in TESTS if t not in old and t not in HOLES]
            + [t for t in TESTS if t in HOLES])


def mutmut_config(work: Path) -> str:
    q = lambda xs: "[" + ", ".join(json.dumps(x) for x in xs) + "]"  # noqa: E731
    return f"""
[tool.mutmut]
# written by tools/mutation/run.py prepare
source_paths = ["hil"]
only_mutate = {q(TARGETS)}
also_copy = ["configs"]
disable_mutation_types = {q(DISABLED)}
pytest_add_cli_args = ["-p", "mutmut_harness", "-p", "no:cacheprovider", "-m", "not stack"]
pytest_add_cli_args_test_selection = {q(tests_in(work))}
use_git_change_detection = false
# a mutant's wall-clock limit is timeout_multiplier x (its tests' call time in the stats run + 1 s); the
# fixtures' time (simulations, the `hil simulate` subprocesses) is not in it, so it must be generous
timeout_multiplier = 10.0
"""


def env_for(work: Path, cache: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.update({
        "PYTHONPATH": str(work / "_harness"),
        "NUMBA_CACHE_DIR": str(work / "_numba"),
        "MUTATION_ORACLE_CACHE": str(cache / "oracle"),
        "MUTATION_HITS_DIR": str(work / "_hits"),
        "MUTATION_FILE_ORDER": ",".join(file_order(work)),
        "MUTATION_KILLS_DIR": str(work / "_kills"),
    })
    return env


def write_config(work: Path) -> None:
    """The [tool.mutmut] table at the end of the copy's pyproject.toml (replaced if there)."""
    text = (work / "pyproject.toml").read_text()
    text = text.split("\n[tool.mutmut]\n")[0].rstrip("\n") + "\n"
    (work / "pyproject.toml").write_text(text + mutmut_config(work))


def cmd_prepare(a: argparse.Namespace) -> None:
    work = Path(a.work)
    if work.exists():
        sys.exit(f"{work} exists; remove it first")
    work.mkdir(parents=True)
    subprocess.run(f"git -C {ROOT} archive {a.rev} | tar -x -C {work}", shell=True, check=True)
    if a.tests_rev:
        shutil.rmtree(work / "tests")
        subprocess.run(f"git -C {ROOT} archive {a.tests_rev} tests | tar -x -C {work}", shell=True, check=True)
    write_config(work)
    (work / "_harness").mkdir()
    for name in ("mutmut_harness.py", "sitecustomize.py"):
        shutil.copy(HERE / name, work / "_harness" / name)
    rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", a.rev], capture_output=True, text=True).stdout
    # Test files byte-identical at BEFORE_REV: a mutant they kill is killed "before" too (see cmd_score).
    old = []
    for t in TESTS:
        then = subprocess.run(["git", "-C", str(ROOT), "show", f"{a.before_rev}:tests/{t}"], capture_output=True)
        if then.returncode == 0 and (work / "tests" / t).exists() and then.stdout == (work / "tests" / t).read_bytes():
            old.append(t)
    (work / "_prepared.json").write_text(json.dumps({"rev": rev.strip(), "tests_rev": a.tests_rev,
                                                     "before_rev": a.before_rev, "tests": tests_in(work),
                                                     "old_tests": old}, indent=1) + "\n")
    print(f"{work}: {a.rev} ({rev.strip()[:10]}), tests from {a.tests_rev or a.rev}: {', '.join(tests_in(work))}")
    print(f"unchanged since {a.before_rev} (run first): {', '.join(old)}")


def sampled(name: str, k: int) -> bool:
    return k <= 1 or int(hashlib.sha1(name.encode()).hexdigest(), 16) % k == 0


def mutmut_names(work: Path) -> list[str]:
    """Every mutant mutmut makes of the targets, by its own generator (run in `work`, for its config)."""
    code = """
import json, sys
from pathlib import Path
from mutmut.configuration import config
from mutmut.mutation.file_mutation import mutate_file_contents
from mutmut.utils.format_utils import get_mutant_name
names = []
for f in sys.argv[1:]:
    if config().should_mutate(f):
        m = mutate_file_contents(f, Path(f).read_text(), None, None)
        names += [get_mutant_name(Path(f), n) for n in m.mutant_names]
print(json.dumps(names))
"""
    out = subprocess.run([str(PY), "-c", code, *modules(work)], cwd=work, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def cmd_mutmut(a: argparse.Namespace) -> None:
    work = Path(a.work)
    names = [n for n in mutmut_names(work) if sampled(n, a.sample)]
    if a.match:
        names = [n for n in names if any(fnmatch.fnmatch(n, p) for p in a.match)]
    if a.unfinished:  # only those without a kill yet: unchecked, survived, no tests
        res = results(work, a.sample)
        done = {k for st in res.values() for k, v in st.items() if v["now"] in ("killed", "segfault")}
        names = [n for n in names if n not in done]
    print(f"{len(names)} mutants (sample 1 in {a.sample})", flush=True)
    (work / "_hits").mkdir(exist_ok=True)
    args = [str(NETNS), str(MUTMUT), "run", "--max-children", str(a.max_children)]
    if a.sample > 1 or a.match or a.unfinished:
        args += names
    t0 = time.time()
    subprocess.run(args, cwd=work, env=env_for(work, Path(a.cache)), check=False)
    print(f"mutmut: {time.time() - t0:.0f} s")


# -- physics.py: the @njit kernels mutmut skips --------------------------------------------------------

PHYSICS = "hil/plant/physics.py"


def physics_mutants(work: Path) -> list[tuple[str, str, str]]:
    """(name, mutated source of physics.py, one-line description) for each mutant, in source order."""
    code = r"""
import json, sys
from pathlib import Path
import libcst as cst
from libcst.metadata import MetadataWrapper
from mutmut.mutation import file_mutation as fm
from mutmut.mutation.mutators import mutation_operators
from mutmut.mutation.pragma_handling import get_ignored_lines

class Visitor(fm.MutationVisitor):
    def _skip_node_and_children(self, node):
        if isinstance(node, cst.FunctionDef) and node.decorators:
            return False  # the @njit kernels: mutmut would skip them for its trampolines, which we do not use
        return super()._skip_node_and_children(node)

path = sys.argv[1]
src = Path(path).read_text()
module = cst.parse_module(src)
wrapper = MetadataWrapper(module)
visitor = Visitor(mutation_operators, get_ignored_lines(path, src, wrapper, None), None)
visited = wrapper.visit(visitor)
out, count = [], {}
for mu in visitor.mutations:
    fn = mu.contained_by_top_level_function
    if fn is None:
        continue
    count[fn.name.value] = count.get(fn.name.value, 0) + 1
    name = f"hil.plant.physics.x_{fn.name.value}__mutmut_{count[fn.name.value]}"
    new = fm.deep_replace(visited, mu.original_node, mu.mutated_node).code
    line = mu.source_span.start_line if mu.source_span else 0
    def text(node):
        try:
            return (visited.code_for_node(node).strip().splitlines() or [""])[0]
        except Exception:
            return "<removed>"
    before, after = text(mu.original_node), text(mu.mutated_node)
    out.append([name, new, f"line {line}: {before[:70]!r} -> {after[:70]!r}"])
print(json.dumps(out))
"""
    done = subprocess.run([str(PY), "-c", code, PHYSICS], cwd=work, capture_output=True, text=True, check=True)
    return [tuple(x) for x in json.loads(done.stdout)]


def cmd_physics(a: argparse.Namespace) -> None:
    work = Path(a.work)
    results_path = work / "_physics.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {}
    mutants = [m for m in physics_mutants(work) if sampled(m[0], a.sample)]
    if a.only:
        mutants = [m for m in mutants if m[0] in a.only]
    todo = [m for m in mutants if a.rerun or m[0] not in results]
    print(f"physics.py: {len(mutants)} mutants (sample 1 in {a.sample}), {len(todo)} to run", flush=True)
    tests = tests_in(work)
    cache = Path(a.cache)
    orig = (work / PHYSICS).read_text()

    # A worker tree per job: the mutant is written into its hil/plant/physics.py.
    workers = []
    for i in range(a.jobs):
        w = work / "_phys" / f"w{i}"
        if not w.exists():
            w.mkdir(parents=True)
            for part in ("hil", "tests", "configs", "pyproject.toml"):
                src = work / part
                (shutil.copytree if src.is_dir() else shutil.copy)(src, w / part)
        workers.append(w)
    free = list(workers)

    def baseline_time() -> float:
        w = workers[0]
        (w / PHYSICS).write_text(orig)
        t0 = time.time()
        rc = run_tests(w, tests, cache, timeout=1800, mutant="")
        if rc != 0:
            sys.exit(f"the tests fail on the unmutated source (exit {rc}) in {w}")
        return time.time() - t0

    base = baseline_time() if todo else 0.0
    print(f"baseline (unmutated, compile included): {base:.0f} s", flush=True)

    def one(m: tuple[str, str, str]) -> None:
        name, source, desc = m
        w = free.pop()
        try:
            (w / PHYSICS).write_text(source)
            t0 = time.time()
            rc = run_tests(w, tests, cache, timeout=max(60.0, 5 * base), mutant=name)
            dt = time.time() - t0
        finally:
            (w / PHYSICS).write_text(orig)
            free.append(w)
        results[name] = {"exit": rc, "s": round(dt, 1), "what": desc}
        status = {0: "survived", 1: "killed"}.get(rc, "timeout" if rc == -9 else f"killed (exit {rc})")
        print(f"{name}: {status} in {dt:.0f} s  {desc}", flush=True)
        results_path.write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")

    with ThreadPoolExecutor(max_workers=a.jobs) as ex:
        list(ex.map(one, todo))


def run_tests(w: Path, tests: list[str], cache: Path, timeout: float, mutant: str) -> int:
    env = env_for(w.parents[1], cache)  # w = WORK/_phys/wN
    env["MUTANT_UNDER_TEST"] = mutant  # only for the harness's kill log: this tree has no trampolines
    env["PYTHONPATH"] = f"{w.parents[1] / '_harness'}:{w}"
    env["NUMBA_CACHE_DIR"] = str(w / "_numba")
    args = [str(NETNS), str(PY), "-m", "pytest", "-x", "-q", "-p", "mutmut_harness", "-p", "no:cacheprovider",
            "-m", "not stack", *tests]
    p = subprocess.Popen(args, cwd=w, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
    try:
        return p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, 9)
        p.wait()
        return -9


# -- survivors against tests written since the run ----------------------------------------------------

def cmd_recheck(a: argparse.Namespace) -> None:
    """Run each surviving mutant against `--tests` only (the holes' tests, written after the run),
    without mutmut's machinery: in a copy of mutants/ (the trampolined source) with MUTANT_UNDER_TEST
    set, which the trampolines read at import. physics.py's survivors are written into a worker tree."""
    work = Path(a.work)
    res = results(work, a.sample)
    names = a.only or sorted(k for st in res.values() for k, v in st.items() if v["now"] in ("survived", "no tests"))
    tree = work / "_recheck"
    if tree.exists():
        shutil.rmtree(tree)
    shutil.copytree(work / "mutants", tree, ignore=shutil.ignore_patterns("*.meta", "*.spans", "mutmut-*"))
    for t in a.tests:
        shutil.copy(ROOT / t, tree / t)
    phys = {m[0]: m[1] for m in physics_mutants(work)} if any(n.startswith("hil.plant.physics.") for n in names) else {}
    out_path = work / "_recheck.json"
    done = json.loads(out_path.read_text()) if out_path.exists() else {}
    cache = Path(a.cache)

    def one(name: str) -> None:
        w = tree
        env = env_for(work, cache)
        env["MUTANT_UNDER_TEST"] = name
        env["MUTATION_KILLS_DIR"] = str(work / "_recheck_kills")
        if name in phys:  # a fresh tree with the mutated kernel (numba recompiles it)
            w = work / "_phys" / f"re_{name.rsplit('_', 1)[1]}"
            if w.exists():
                shutil.rmtree(w)
            w.mkdir(parents=True)
            for part in ("hil", "tests", "configs", "pyproject.toml"):
                (shutil.copytree if (work / part).is_dir() else shutil.copy)(work / part, w / part)
            for t in a.tests:
                shutil.copy(ROOT / t, w / t)
            (w / PHYSICS).write_text(phys[name])
            env["NUMBA_CACHE_DIR"] = str(w / "_numba")
        env["PYTHONPATH"] = f"{work / '_harness'}:{w}"
        t0 = time.time()
        p = subprocess.run([str(NETNS), str(PY), "-m", "pytest", "-x", "-q", "-p", "mutmut_harness", "-p",
                            "no:cacheprovider", *a.tests], cwd=w, env=env, capture_output=True, text=True)
        done[name] = {"exit": p.returncode, "s": round(time.time() - t0, 1), "tests": a.tests}
        print(f"{name}: {'killed' if p.returncode == 1 else 'survived' if p.returncode == 0 else p.returncode}",
              flush=True)

    # The tests must pass on the unmutated source of the run first (a failure there is no kill).
    base = subprocess.run([str(NETNS), str(PY), "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *a.tests],
                          cwd=tree, env={**env_for(work, cache), "PYTHONPATH": f"{work / '_harness'}:{tree}"},
                          capture_output=True, text=True)
    if base.returncode != 0:
        sys.exit(f"{' '.join(a.tests)} fail on the unmutated source of {work}:\n{base.stdout[-3000:]}")
    with ThreadPoolExecutor(max_workers=a.jobs) as ex:
        list(ex.map(one, names))
    out_path.write_text(json.dumps(done, indent=1, sort_keys=True) + "\n")


# -- the score ---------------------------------------------------------------------------------------

STATUS = {1: "killed", 2: "killed", 3: "killed", 0: "survived", 33: "no tests", 5: "no tests",
          None: "not checked", 36: "timeout", -24: "timeout", 24: "timeout", 152: "timeout", 255: "timeout",
          -9: "timeout", -11: "segfault"}
KILLED = ("killed", "timeout", "segfault")


def kill_log(work: Path) -> dict[str, tuple[str | None, str | None]]:
    """mutant -> (first failing test, last test started), from the harness's logs."""
    out: dict[str, list] = {}
    for f in sorted((work / "_kills").glob("*.tsv")):
        for line in f.read_text().splitlines():
            mutant, event, test = line.split("\t")
            rec = out.setdefault(mutant, [None, None])
            if event == "failed" and rec[0] is None:
                rec[0] = test
            elif event == "start":
                rec[1] = test
    return {k: (v[0], v[1]) for k, v in out.items()}


COLUMNS = ("before", "issue6", "now")


def results(work: Path, sample: int) -> dict[str, dict[str, dict]]:
    """module -> mutant -> {"before", "issue6", "now": status, "by": test}, for the sampled mutants.

    "now" is mutmut's verdict with every test file in TESTS. The others are the verdicts of fewer files:
    "before" of the files unchanged since BEFORE_REV (the suite before issue 6's tests), "issue6" of all
    but HOLES (the suite as issue 6 left it, before the mutation run's own tests). The files run in
    that order (file_order) and -x ends a run at its first failure, so a mutant that a group kills
    fails first in that group, and one that only a later group kills got through all earlier ones.
    A timed-out mutant counts for the file of the test it hung in.
    """
    old = set(prepared(work).get("old_tests", []))
    log = kill_log(work)
    out: dict[str, dict[str, dict]] = {}

    def verdict(name: str, now: str) -> dict:
        failed, last = log.get(name, (None, None))
        by = failed or last
        v = {"now": now, "by": by if now in KILLED else None}
        for col, files in (("before", old), ("issue6", set(TESTS) - set(HOLES))):
            if now not in KILLED or by is None:
                v[col] = now  # survived, or failed before any test started (import, collection)
            else:
                v[col] = now if Path(by.split("::")[0]).name in files else "survived"
        return v

    rechecked = json.loads((work / "_recheck.json").read_text()) if (work / "_recheck.json").exists() else {}

    def recheck(v: dict, name: str) -> dict:
        if v["now"] in ("survived", "no tests") and rechecked.get(name, {}).get("exit") == 1:
            v = {**v, "now": "killed", "by": "recheck: " + " ".join(rechecked[name]["tests"])}
        return v

    for mod in modules(work):
        meta = work / "mutants" / f"{mod}.meta"
        if meta.exists():
            codes = json.loads(meta.read_text()).get("exit_code_by_key", {})
            out[mod] = {k: recheck(verdict(k, STATUS.get(v, "suspicious")), k) for k, v in codes.items()
                        if sampled(k, sample)}
    phys = work / "_physics.json"
    if phys.exists():
        out[PHYSICS] = {k: recheck(verdict(k, STATUS.get(v["exit"], "killed")), k)
                        for k, v in json.loads(phys.read_text()).items() if sampled(k, sample)}
    return out


def cmd_score(a: argparse.Namespace) -> None:
    work = Path(a.work)
    res = results(work, a.sample)
    cell = lambda k, n: f"{k:4d}/{n:<4d} {100 * k / n if n else 0:5.1f}%"  # noqa: E731
    print(f"{'module':28s} {'before issue 6':>16s} {'issue 6':>16s} {'+ holes':>16s}")
    tot = {c: [0, 0] for c in COLUMNS}
    unchecked = 0
    for mod, st in res.items():
        checked = {k: v for k, v in st.items() if v["now"] != "not checked"}
        unchecked += len(st) - len(checked)
        cells = []
        for c in COLUMNS:
            k = sum(v[c] in KILLED for v in checked.values())
            tot[c][0] += k
            tot[c][1] += len(checked)
            cells.append(cell(k, len(checked)))
        print(f"{mod:28s} " + " ".join(f"{x:>16s}" for x in cells))
    print(f"{'all':28s} " + " ".join(f"{cell(*tot[c]):>16s}" for c in COLUMNS)
          + (f"   ({unchecked} not checked)" if unchecked else ""))
    if a.survivors:
        for st in res.values():
            for k, v in sorted(st.items()):
                if v["now"] not in KILLED and v["now"] != "not checked":
                    print(f"{v['now']:9s} {k}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1, sort_keys=True) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("prepare", help="scratch copy of a commit, with the [tool.mutmut] config")
    p.add_argument("work")
    p.add_argument("--rev", default="HEAD")
    p.add_argument("--tests-rev", help="take tests/ from this commit instead")
    p.add_argument("--before-rev", default=BEFORE_REV, help="the commit the 'before' score is of")
    for name in ("mutmut", "physics", "recheck", "score"):
        p = sub.add_parser(name)
        p.add_argument("work")
        p.add_argument("--sample", type=int, default=1, help="keep 1 mutant in K (by name hash)")
        p.add_argument("--cache", default="/tmp/hil-mutation-cache", help="the oracle's memo (shared by runs)")
        if name == "mutmut":
            p.add_argument("--max-children", type=int, default=2)
            p.add_argument("--match", nargs="*", help="only the mutants whose name matches one of these globs")
            p.add_argument("--unfinished", action="store_true",
                           help="only the mutants not killed yet (timed-out ones again too)")
        if name == "recheck":
            p.add_argument("--tests", nargs="+", default=[f"tests/{t}" for t in HOLES])
            p.add_argument("--jobs", type=int, default=2)
            p.add_argument("--only", nargs="*", help="these mutants only (default: every survivor)")
        if name == "physics":
            p.add_argument("--jobs", type=int, default=2)
            p.add_argument("--rerun", action="store_true", help="run mutants that have a result again")
            p.add_argument("--only", nargs="*", help="these mutants only")
        if name == "score":
            p.add_argument("--survivors", action="store_true")
            p.add_argument("--json")
    a = ap.parse_args()
    {"prepare": cmd_prepare, "mutmut": cmd_mutmut, "physics": cmd_physics, "recheck": cmd_recheck,
     "score": cmd_score}[a.cmd](a)


if __name__ == "__main__":
    main()
