"""Mutation testing of tisim's numerics with cosmic-ray: init -> filter -> exec -> report, per group.

    python bench/mutation/run.py                     # every group in groups.toml, a fresh session each
    python bench/mutation/run.py --per-module 6      # a smaller sample
    python bench/mutation/run.py --group kernel      # one group (repeatable)
    python bench/mutation/run.py --rerun-survivors   # keep the sessions, run their survivors again
    python bench/mutation/run.py --report-only       # rewrite REPORT.md / report.json from the sessions

(``make mutate`` installs the ``mutate`` extra and runs the first.)  Each group of
``groups.toml`` names the modules it mutates and the test files that cover them: its test
command is ``pytest -x -q -p no:cacheprovider <those files>`` with a per-mutant timeout (the
whole suite takes far too long per mutant: a Taichi compile is several seconds).

cosmic-ray mutates the module file on disk (which Taichi's source-inspected ``ti.func`` /
``ti.kernel`` need) and puts it back after each mutant.  The filter marks SKIPPED in each
session's database:

* the operators not in ``OPERATORS`` (bit shifts, arithmetic turned bitwise, exception
  replacement, decorator removal, variable insertion/replacement, zero-iteration loops),
* mutants inside strings, f-strings, docstrings, the argument of a ``raise`` (an error message),
  type annotations, ``__all__``, and lines marked ``# pragma: no mutate``,
* all but a deterministic sample: ``--per-module`` mutation sites per module (seeded by
  ``--seed`` and the module path), one mutant drawn per site; the same code gives the same sample.

The report lists every survivor; ``equivalent.toml`` (kept by hand) marks those that are
equivalent, with the reason.  Score = killed / (run - equivalent); timeouts count as killed.
"""

from __future__ import annotations

import argparse
import ast
import datetime as _dt
import json
import os
import platform
import random
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import tomllib

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
WORK = HERE / ".work"

#: The operators run (a regular expression each, matched whole against cosmic-ray's names).
OPERATORS = [
    r"core/ReplaceBinaryOperator_(Add|Sub|Mul|Div|FloorDiv|Mod|Pow)_(Add|Sub|Mul|Div|FloorDiv|Mod|Pow)",
    r"core/ReplaceBinaryOperator_(BitOr|BitAnd|BitXor)_(BitOr|BitAnd|BitXor)",  # masks: & | ^ on bool arrays
    r"core/ReplaceComparisonOperator_.*",
    r"core/ReplaceUnaryOperator_(USub_UAdd|UAdd_USub|Delete_USub|Delete_Not|Delete_Invert)",
    r"core/AddNot",
    r"core/Replace(True|False)With(True|False)",
    r"core/Replace(And|Or)With(And|Or)",
    r"core/Replace(Break|Continue)With(Break|Continue)",
    r"core/NumberReplacer",
]
_OPERATORS = re.compile("|".join(f"(?:{p})" for p in OPERATORS))
_PRAGMA = re.compile(r"#.*pragma:.*no mutate")


def _cosmic_ray_version() -> str:
    try:
        from importlib.metadata import version

        return version("cosmic-ray")
    except Exception:  # noqa: BLE001 - not installed: the caller says so
        return "not installed"


# --- configuration ------------------------------------------------------------------------------------------------


@dataclass
class Group:
    name: str
    modules: list[str]
    tests: list[str]
    timeout: float
    max_per_module: int | None = None  # a slow group's cap on the sample

    def test_command(self) -> str:
        return shlex.join([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *self.tests])


def load_groups(path: Path) -> tuple[dict, list[Group]]:
    spec = tomllib.loads(path.read_text())
    settings = spec.get("settings", {})
    groups = [Group(g["name"], list(g["modules"]), list(g["tests"]), float(g.get("timeout", settings.get("timeout", 120))),
                    g.get("max_per_module")) for g in spec["group"]]
    return settings, groups


def write_config(group: Group, path: Path) -> None:
    modules = ", ".join(json.dumps(m) for m in group.modules)
    path.write_text(
        "[cosmic-ray]\n"
        f"module-path = [{modules}]\n"
        f"timeout = {group.timeout}\n"
        "excluded-modules = []\n"
        f"test-command = {json.dumps(group.test_command())}\n\n"
        "[cosmic-ray.distributor]\n"
        'name = "local"\n'
    )


# --- the filter -------------------------------------------------------------------------------------------------


def _spans(source: str) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """(start, end) spans, (line, col), of code whose mutants are not worth running: strings and
    f-strings (docstrings included), error messages (a raise's argument), annotations, ``__all__``."""
    tree = ast.parse(source)
    spans = []

    def add(node):
        if node is not None and getattr(node, "end_lineno", None) is not None:
            spans.append(((node.lineno, node.col_offset), (node.end_lineno, node.end_col_offset)))

    for node in ast.walk(tree):
        if isinstance(node, ast.JoinedStr) or (isinstance(node, ast.Constant) and isinstance(node.value, str)):
            add(node)
        elif isinstance(node, ast.Raise):
            add(node.exc)
        elif isinstance(node, ast.arg):
            add(node.annotation)
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            add(node.returns)
        elif isinstance(node, ast.AnnAssign):
            add(node.annotation)
        elif isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets):
            add(node)
    return spans


def _inside(pos: tuple[int, int], spans) -> bool:
    return any(start <= tuple(pos) < end for start, end in spans)


def group_sample(group: Group, per_module: int) -> int:
    """Sites per module for ``group``: ``per_module`` (0: all), capped by the group's ``max_per_module``."""
    if group.max_per_module is None or per_module == 0:
        return per_module
    return min(per_module, group.max_per_module)


def filter_session(db_path: Path, per_module: int, seed: int) -> dict:
    """Mark SKIPPED every job that is not a sampled, realistic mutant; returns counts per module."""
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    counts: dict[str, dict] = {}
    with use_db(str(db_path), WorkDB.Mode.open) as db:
        items = sorted(db.pending_work_items,
                       key=lambda w: (str(w.mutations[0].module_path), w.mutations[0].operator_name,
                                      w.mutations[0].occurrence))
        skip: dict[str, list[str]] = {}
        by_module: dict[str, list] = {}
        sources: dict[str, tuple[list[str], list]] = {}
        for item in items:
            m = item.mutations[0]
            module = str(m.module_path)
            if module not in sources:
                text = (ROOT / module).read_text()
                sources[module] = (text.splitlines(), _spans(text))
            lines, spans = sources[module]
            row = m.start_pos[0]
            line = lines[row - 1] if 0 < row <= len(lines) else ""
            c = counts.setdefault(module, {"generated": 0, "operator": 0, "context": 0, "eligible": 0, "sampled": 0})
            c["generated"] += 1
            if not _OPERATORS.fullmatch(m.operator_name):
                c["operator"] += 1
                skip.setdefault("operator filtered", []).append(item.job_id)
            elif _PRAGMA.search(line) or _inside(m.start_pos, spans):
                c["context"] += 1
                skip.setdefault("string, message, annotation or pragma", []).append(item.job_id)
            else:
                c["eligible"] += 1
                by_module.setdefault(module, []).append(item)
        for module, eligible in by_module.items():
            rng = random.Random(f"{seed}:{module}")
            sites: dict[tuple, list] = {}
            for item in eligible:
                m = item.mutations[0]
                sites.setdefault((tuple(m.start_pos), tuple(m.end_pos)), []).append(item)
            keys = sorted(sites)
            chosen = set(rng.sample(keys, min(per_module, len(keys)))) if per_module > 0 else set(keys)
            for key in keys:  # one mutant per chosen site, drawn by the site alone (a larger sample keeps it)
                pick = random.Random(f"{seed}:{module}:{key}").choice(sites[key]) if key in chosen else None
                for item in sites[key]:
                    if item is not pick:
                        skip.setdefault("not in the sample", []).append(item.job_id)
            counts[module]["sampled"] = len(chosen)
        for reason, job_ids in skip.items():
            db.set_multiple_results(job_ids, WorkResult(output=reason, worker_outcome=WorkerOutcome.SKIPPED))
    return counts


# --- running ------------------------------------------------------------------------------------------------------


def _cosmic_ray(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "cosmic_ray.cli", *args], cwd=ROOT, check=True)


def _modules_clean(modules: list[str]) -> bool:
    return subprocess.run(["git", "diff", "--quiet", "--", *modules], cwd=ROOT).returncode == 0


def baseline(group: Group) -> float:
    """Run the group's tests on the unmutated code; they must pass.  Returns the seconds taken."""
    start = time.perf_counter()
    proc = subprocess.run(shlex.split(group.test_command()), cwd=ROOT, capture_output=True, text=True,
                          timeout=max(group.timeout, 600))
    if proc.returncode != 0:
        sys.exit(f"baseline of group {group.name} fails; fix the tests first:\n{proc.stdout[-3000:]}{proc.stderr[-2000:]}")
    return time.perf_counter() - start


def sample_only(group: Group, per_module: int, seed: int) -> dict:
    """init + filter into a scratch session: what a run would mutate, without running it."""
    WORK.mkdir(exist_ok=True)
    cfg, db = WORK / f"{group.name}.dry.toml", WORK / f"{group.name}.dry.sqlite"
    write_config(group, cfg)
    db.unlink(missing_ok=True)
    _cosmic_ray("init", str(cfg), str(db))
    return filter_session(db, group_sample(group, per_module), seed)


def run_group(group: Group, per_module: int, seed: int, rerun_survivors: bool) -> dict:
    WORK.mkdir(exist_ok=True)
    cfg, db = WORK / f"{group.name}.toml", WORK / f"{group.name}.sqlite"
    write_config(group, cfg)
    info: dict = {"group": group.name, "test_command": group.test_command(), "timeout": group.timeout}
    t0 = time.perf_counter()
    meta = WORK / f"{group.name}.json"
    rerun = rerun_survivors and db.exists()
    if rerun and meta.exists():  # keep the first run's figures; add the rerun's
        info = {**json.loads(meta.read_text()), "test_command": group.test_command(), "timeout": group.timeout}
    info["baseline_s"] = round(baseline(group), 1)
    if rerun:
        info["rerun"] = _forget_survivors(db)
    else:
        db.unlink(missing_ok=True)
        _cosmic_ray("init", str(cfg), str(db))
        info["sites_per_module"] = group_sample(group, per_module)
        info["filter"] = filter_session(db, info["sites_per_module"], seed)
    _cosmic_ray("exec", str(cfg), str(db))
    info["rerun_seconds" if rerun else "seconds"] = round(time.perf_counter() - t0, 1)
    if not _modules_clean(group.modules):
        sys.exit(f"group {group.name}: a module was left mutated; `git checkout -- {' '.join(group.modules)}`")
    meta.write_text(json.dumps(info, indent=1))
    return info


def _forget_survivors(db_path: Path) -> int:
    """Drop the results of the survivors and the timeouts so that exec runs them again (with the current tests)."""
    from cosmic_ray.work_db import WorkDB, WorkResultStorage, use_db
    from cosmic_ray.work_item import TestOutcome

    with use_db(str(db_path), WorkDB.Mode.open) as db, db._session_maker.begin() as session:  # noqa: SLF001
        query = session.query(WorkResultStorage).filter(
            (WorkResultStorage.test_outcome == TestOutcome.SURVIVED) | (WorkResultStorage.output == "timeout"))
        n = query.count()
        query.delete()
    return n


# --- the report -------------------------------------------------------------------------------------------------


@dataclass
class Mutant:
    module: str
    line: int
    col: int
    operator: str
    occurrence: int
    definition: str | None
    outcome: str  # killed | timeout | survived | incompetent
    diff: str
    source_line: str = ""
    mutated_line: str = ""
    equivalent: str | None = None
    extra: dict = field(default_factory=dict)

    @property
    def key(self) -> str:
        """Stable across edits elsewhere in the module: what the line was and what it became."""
        return f"{self.module} | {self.operator} | {self.source_line.strip()} | {self.mutated_line.strip()}"


def _changed_lines(diff: str) -> tuple[str, str]:
    minus = [ln[1:] for ln in diff.splitlines() if ln.startswith("-") and not ln.startswith("---")]
    plus = [ln[1:] for ln in diff.splitlines() if ln.startswith("+") and not ln.startswith("+++")]
    return " / ".join(s.strip() for s in minus), " / ".join(s.strip() for s in plus)


def load_equivalent(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return tomllib.loads(path.read_text()).get("equivalent", [])


def _matches(mark: dict, m: Mutant) -> bool:
    return (mark["module"] == m.module and mark["operator"] == m.operator
            and mark["line"].strip() == m.source_line.strip() and mark["mutated"].strip() == m.mutated_line.strip())


def collect(groups: list[Group], equivalent: list[dict]) -> tuple[list[Mutant], dict]:
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import TestOutcome, WorkerOutcome

    mutants, infos = [], {}
    for group in groups:
        db = WORK / f"{group.name}.sqlite"
        if not db.exists():
            continue
        meta = WORK / f"{group.name}.json"
        infos[group.name] = json.loads(meta.read_text()) if meta.exists() else {"group": group.name}
        with use_db(str(db), WorkDB.Mode.open) as session:
            for item, result in session.completed_work_items:
                if result.worker_outcome == WorkerOutcome.SKIPPED:
                    continue
                m = item.mutations[0]
                if result.worker_outcome != WorkerOutcome.NORMAL:
                    outcome = "incompetent"
                elif result.test_outcome == TestOutcome.SURVIVED:
                    outcome = "survived"
                elif result.test_outcome == TestOutcome.KILLED:
                    outcome = "timeout" if result.output == "timeout" else "killed"
                else:
                    outcome = "incompetent"
                minus, plus = _changed_lines(result.diff or "")
                mutant = Mutant(str(m.module_path), m.start_pos[0], m.start_pos[1], m.operator_name, m.occurrence,
                                m.definition_name, outcome, result.diff or "", minus, plus)
                if outcome == "survived":
                    mark = next((e for e in equivalent if _matches(e, mutant)), None)
                    mutant.equivalent = mark["reason"] if mark else None
                mutants.append(mutant)
    mutants.sort(key=lambda m: (m.module, m.line, m.col, m.operator))
    return mutants, infos


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for ln in Path("/proc/cpuinfo").read_text().splitlines():
            if ln.startswith("model name"):
                cpu = ln.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    return f"{os.cpu_count()} cores, {cpu}; load average at the end {load}"


def write_report(groups: list[Group], settings: dict, run_seconds: float | None) -> dict:
    equivalent = load_equivalent(HERE / "equivalent.toml")
    mutants, infos = collect(groups, equivalent)
    per_module: dict[str, dict] = {}
    for m in mutants:
        row = per_module.setdefault(m.module, {"run": 0, "killed": 0, "timeout": 0, "survived": 0, "equivalent": 0,
                                               "incompetent": 0})
        row["run"] += 1
        row[m.outcome] += 1
        if m.outcome == "survived" and m.equivalent:
            row["equivalent"] += 1
    total = {k: sum(r[k] for r in per_module.values()) for k in ("run", "killed", "timeout", "survived", "equivalent",
                                                                   "incompetent")}

    def score(r):
        denominator = r["run"] - r["equivalent"] - r["incompetent"]
        return (r["killed"] + r["timeout"]) / denominator if denominator else 1.0

    seconds = run_seconds if run_seconds is not None else sum(i.get("seconds", 0) for i in infos.values())
    rerun_seconds = sum(i.get("rerun_seconds", 0) for i in infos.values())
    data = {
        "tool": "cosmic-ray", "version": _cosmic_ray_version(),
        "date": _dt.date.today().isoformat(), "machine": _machine(), "python": platform.python_version(),
        "run_seconds": round(seconds, 1), "rerun_seconds": round(rerun_seconds, 1),
        "rerun_mutants": sum(i.get("rerun", 0) for i in infos.values()), "per_module_sample": settings.get("per_module"), "seed": settings.get("seed"),
        "operators": OPERATORS, "groups": infos,
        "modules": {k: {**v, "score": round(score(v), 4)} for k, v in sorted(per_module.items())},
        "total": {**total, "score": round(score(total), 4)},
        "survivors": [{"module": m.module, "line": m.line, "operator": m.operator, "definition": m.definition,
                       "key": m.key, "source_line": m.source_line, "mutated_line": m.mutated_line, "diff": m.diff, "marking": "equivalent" if m.equivalent else "not killed",
                       "reason": m.equivalent} for m in mutants if m.outcome == "survived"],
        "incompetent": [{"module": m.module, "line": m.line, "operator": m.operator} for m in mutants
                        if m.outcome == "incompetent"],
    }
    first = WORK / "first_run.json"
    if first.exists():  # its score with today's equivalent markings
        f = data["first_run"] = json.loads(first.read_text())
        for s in f["survivors"]:
            module, operator = s["module"], s["operator"]
            line, mutated = (s["source_line"], s["mutated_line"]) if "source_line" in s else s["key"].split(" | ", 3)[2:]
            line, mutated = line.strip(), mutated.strip()
            mark = next((e for e in equivalent if e["module"] == module and e["operator"] == operator
                         and e["line"].strip() == line and e["mutated"].strip() == mutated), None)
            s["marking"], s["reason"] = ("equivalent", mark["reason"]) if mark else ("not killed", None)
        ft = f["total"]
        ft["equivalent"] = sum(s["marking"] == "equivalent" for s in f["survivors"])
        ft["score"] = round(score(ft), 4)
    (HERE / "report.json").write_text(json.dumps(data, indent=1) + "\n")
    (HERE / "REPORT.md").write_text(_markdown(data, groups))
    return data


def _markdown(d: dict, groups: list[Group]) -> str:
    t = d["total"]
    out = [
        "# Mutation score",
        "",
        "Written by `bench/mutation/run.py` (`make mutate`); do not edit by hand: mark equivalent survivors in",
        "`bench/mutation/equivalent.toml` and rerun (`python bench/mutation/run.py --report-only` rewrites this file).",
        "",
        f"- Tool: cosmic-ray {d['version']} (Python {d['python']})",
        f"- Date: {d['date']}",
        f"- Machine: {d['machine']}",
        f"- Run time: {d['run_seconds']:.0f} s ({d['run_seconds'] / 60:.1f} min), all groups, niced, one mutant at a time"
        + (f"; then the {d['rerun_mutants']} survivors run again with the tests added since "
           f"(`--rerun-survivors`, {d['rerun_seconds']:.0f} s with the baselines)" if d["rerun_mutants"] else ""),
        f"- Sample: {d['per_module_sample']} mutation sites per module (seed {d['seed']}), one mutant per site, drawn",
        "  from the realistic operators (below) outside strings, error messages and annotations; the rest are",
        "  marked SKIPPED in each session (not a full run: 2 cores cannot run thousands of mutants).",
        f"- **Score: {t['score']:.1%}** = killed / (run - equivalent) = {t['killed'] + t['timeout']} / "
        f"({t['run']} - {t['equivalent']})" + (f", {t['incompetent']} incompetent left out" if t["incompetent"] else ""),
    ]
    if "first_run" in d:
        f = d["first_run"]
        now = {s["key"] for s in d["survivors"]}
        out += [f"- First run ({f['date']}, {f['run_seconds']:.0f} s, before the tests added for its survivors): score "
                f"{f['total']['score']:.1%}, {f['total']['survived']} survivors ({f['total']['equivalent']} marked equivalent); "
                f"killed since: {sum(s['key'] not in now for s in f['survivors'])} (listed at the end)"]
    out += [
        "",
        "| module | run | killed | timeouts | survived | equivalent | score |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for module, r in d["modules"].items():
        out.append(f"| `{module}` | {r['run']} | {r['killed']} | {r['timeout']} | {r['survived']} | {r['equivalent']} "
                   f"| {r['score']:.0%} |")
    out.append(f"| **all** | {t['run']} | {t['killed']} | {t['timeout']} | {t['survived']} | {t['equivalent']} "
               f"| **{t['score']:.1%}** |")
    out += ["", "## Groups and their tests", ""]
    for g in groups:
        info = d["groups"].get(g.name, {})
        out.append(f"- **{g.name}**: {', '.join(f'`{m}`' for m in g.modules)} <- {' '.join(f'`{x}`' for x in g.tests)} "
                   f"(timeout {g.timeout:.0f} s; {info.get('sites_per_module', '?')} sites per module; baseline "
                   f"{info.get('baseline_s', '?')} s; group {info.get('seconds', '?')} s)")
    out += ["", "## Survivors", ""]
    if not d["survivors"]:
        out.append("None.")
    for s in d["survivors"]:
        mark = f"equivalent: {s['reason']}" if s["marking"] == "equivalent" else "**not killed** (a gap in the tests)"
        out += [f"### `{s['module']}:{s['line']}` {s['operator'].removeprefix('core/')} ({s['definition']})", "",
                f"Marking: {mark}", "", "```diff", _hunk(s["diff"]), "```", ""]
    if "first_run" in d:
        now = {s["key"] for s in d["survivors"]}
        killed = [s for s in d["first_run"]["survivors"] if s["key"] not in now]
        out += ["## Survivors of the first run killed since", ""]
        out += [f"- `{s['module']}:{s['line']}` {s['operator'].removeprefix('core/')}: `{s['key'].split(' | ')[3]}`"
                for s in killed] or ["None."]
        out.append("")
    out += ["## Operators run", ""] + [f"- `{p}`" for p in d["operators"]] + [""]
    return "\n".join(out)


def _hunk(diff: str) -> str:
    return "\n".join(ln for ln in diff.splitlines() if not ln.startswith(("---", "+++"))).strip()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, default=HERE / "groups.toml")
    parser.add_argument("--per-module", type=int, default=None, help="mutation sites sampled per module (0: all)")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--group", action="append", help="run only these groups (repeatable)")
    parser.add_argument("--rerun-survivors", action="store_true",
                        help="keep the sessions; run their survivors (and timeouts) again")
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--dry-run", action="store_true", help="init and filter only: print the sample's size")
    args = parser.parse_args(argv)
    settings, groups = load_groups(args.config)
    settings["per_module"] = args.per_module if args.per_module is not None else int(settings.get("per_module", 10))
    settings["seed"] = args.seed if args.seed is not None else int(settings.get("seed", 29))
    chosen = [g for g in groups if not args.group or g.name in args.group]
    if args.group and len(chosen) != len(set(args.group)):
        sys.exit(f"unknown group in {args.group}; groups: {[g.name for g in groups]}")
    if args.dry_run:
        for g in chosen:
            for module, c in sample_only(g, settings["per_module"], settings["seed"]).items():
                print(f"{g.name:18s} {module:36s} {c}")
        return 0
    run_seconds = None
    if not args.report_only:
        if _cosmic_ray_version() == "not installed":
            sys.exit("cosmic-ray is not installed: pip install -e '.[mutate]' (or `make mutate`)")
        first = WORK / "first_run.json"
        if args.rerun_survivors and not first.exists():  # the figures before the tests added since
            before = write_report(groups, settings, None)
            first.write_text(json.dumps({k: before[k] for k in ("date", "run_seconds", "total", "modules", "survivors")},
                                        indent=1))
        modules = [m for g in chosen for m in g.modules]
        if not _modules_clean(modules):
            sys.exit("the modules to mutate have uncommitted changes; commit or stash them first")
        start = time.perf_counter()
        for g in chosen:
            info = run_group(g, settings["per_module"], settings["seed"], args.rerun_survivors)
            print(f"[mutate] {g.name}: {info.get('rerun_seconds', info['seconds'])} s", flush=True)
        run_seconds = time.perf_counter() - start if not (args.group or args.rerun_survivors) else None
    data = write_report(groups, settings, run_seconds)
    t = data["total"]
    print(f"[mutate] score {t['score']:.1%}: {t['killed'] + t['timeout']} killed of {t['run']} run, "
          f"{t['survived']} survived ({t['equivalent']} equivalent); bench/mutation/REPORT.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
