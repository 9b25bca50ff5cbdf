"""What a CLI user waits for: `skeljax refine` of one recording, first run and later runs.

Each run is a fresh process (`python -m skeljax refine FILE -o OUT`), timed wall-clock from
launch to exit, in one session side by side:

- `no cache`: `--no-cache` (every run traces and compiles, as before the persistent caches);
- `cold cache`: the first run with an empty cache directory (`SKELJAX_CACHE_DIR` a new folder):
  what a fresh machine sees once;
- `warm, JAX cache only`: later runs with `SKELJAX_PROGRAM_CACHE=off` (JAX's compilation cache:
  the program is still traced and lowered to find its entry);
- `warm cache`: later runs with both (the default: the executable is loaded from the program
  store, `skeljax/_programs.py`, without tracing). The two warm rows alternate;
- `JAX cache warm, store empty`: the program store emptied, JAX's cache kept (a first run with the
  store after runs without it): JAX's cache serves the compilation, and the store compiles it
  once more with that cache bypassed before saving it (a re-serialised executable would miss
  kernels: `lab/program_store_repro.py`); then `warm cache, after that` loads it.

Then (`--profile`, default on) where the time of one warm run goes, measured in a fresh process
per mode by timers and `jax.monitoring` events: importing JAX, equinox + optimistix, skeljax and
its CLI; reading; tracing, lowering, compiling, loading from JAX's cache or from the program
store; the solve itself (the same call again, warm); writing. And the import of `ml_dtypes`
alone (its 0.7 release registers its NumPy ufunc loops in ~2–3 s on this machine), and
`python -X importtime -c "import skeljax._cli"` summed by top-level package (self times).

Run: `python benchmarks/cli_startup.py [--file F] [--repeats 3] [--quick] [--out benchmarks/results]`;
`--warm-only [--baseline DIR]` times the first run and the warm runs with and without the lean warm
path (`skeljax/_cli/_lean.py`), and another checkout's side by side (`cli_startup_warm.md`);
`--batch-only [--baseline DIR]` only `skeljax batch` (and another tree's, rounds alternating).
Default file: the first NTU recording in `../shared/data/kinect_v2/ntu` (or a built-in synthetic
clip written to a temporary NPZ when the shared data is absent).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared" / "data"


def _input(path: Path | None, tmp: Path) -> Path:
    if path is not None:
        return path
    files = sorted((DEFAULT_DATA / "kinect_v2" / "ntu").glob("*.skeleton"))
    if files:
        return files[0]
    import skeljax

    _, noisy = skeljax.synth.kinect_like_demo(seconds=100 / 30)
    out = tmp / "demo.npz"
    skeljax.write(out, noisy.clip)
    return out


_CPU: list[float] = []  # CPU seconds (user + system) of each `_run`, in order


def _run(args: list[str], env: dict, cwd: Path | None = None) -> float:
    """Wall seconds of `python -m skeljax ARGS` run in `cwd` (its CPU seconds appended to `_CPU`).
    `-m` puts the working directory first on `sys.path`: run another checkout from its own folder."""
    import resource

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "skeljax", *args], env=env, capture_output=True, text=True,
                          check=False, cwd=cwd)
    seconds = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    _CPU.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
    # 1 is a result kept without convergence; anything else (or a traceback) is a failed run.
    if proc.returncode not in (0, 1) or (proc.returncode == 1 and "NOT converged" not in proc.stdout):
        raise SystemExit(f"skeljax {' '.join(args)} failed:\n{proc.stderr}")
    return seconds


PROFILE = r"""
import sys, time
t0 = time.perf_counter()
import jax
t1 = time.perf_counter()
import equinox, optimistix
t2 = time.perf_counter()
import skeljax, skeljax._cli
t3 = time.perf_counter()
from collections import defaultdict
events = defaultdict(float)
jax.monitoring.register_event_duration_secs_listener(lambda ev, d, **kw: events.__setitem__(ev, events[ev] + d))
from skeljax._cache import enable_compilation_cache
from skeljax._programs import program_store
enable_compilation_cache()
jax.config.update("jax_enable_x64", False)
t = time.perf_counter(); clips = skeljax.read(sys.argv[1]); t4 = time.perf_counter()
results = [skeljax.refine(c) for c in clips]; t5 = time.perf_counter()
again = [skeljax.refine(c) for c in clips]; t6 = time.perf_counter()
skeljax.write(sys.argv[2], [r.clip for r in results]); t7 = time.perf_counter()
store = program_store()
E = lambda name: events.get("/jax/" + name, 0.0)
out = {"import jax": t1 - t0, "import equinox + optimistix": t2 - t1, "import skeljax + CLI": t3 - t2,
       "read": t4 - t, "refine (first call)": t5 - t4,
       "  tracing": E("core/compile/jaxpr_trace_duration"),
       "  lowering": E("core/compile/jaxpr_to_mlir_module_duration"),
       "  compiling or loading (JAX cache)": E("core/compile/backend_compile_duration"),
       "    of which JAX cache retrieval": E("compilation_cache/cache_retrieval_time_sec"),
       "  program store load": store.stats.load_seconds if store else 0.0,
       "  solve (the same call again, warm)": t6 - t5,
       "write": t7 - t6, "in-process total": t7 - t0}
import json; print("PROFILE" + json.dumps(out))
"""


def _profile(src: Path, env: dict, tmp: Path) -> dict:
    proc = subprocess.run([sys.executable, "-c", PROFILE, str(src), str(tmp / "p.npz")], env=env,
                          capture_output=True, text=True, check=False)
    line = next((x for x in proc.stdout.splitlines() if x.startswith("PROFILE")), None)
    if line is None:
        raise SystemExit(f"profile run failed:\n{proc.stderr}")
    return json.loads(line[len("PROFILE"):])


def _import_seconds(module: str, env: dict) -> float:
    code = f"import time, numpy; t = time.perf_counter(); import {module}; print(time.perf_counter() - t)"
    return float(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                                check=True).stdout)


def _import_breakdown(env: dict, top: int = 8) -> dict[str, float]:
    """Seconds of `import skeljax._cli` by top-level package (`-X importtime` self times)."""
    proc = subprocess.run([sys.executable, "-X", "importtime", "-c", "import skeljax._cli"], env=env,
                          capture_output=True, text=True, check=True)
    totals: dict[str, float] = {}
    for line in proc.stderr.splitlines():
        parts = line.split("|")
        if not line.startswith("import time:") or len(parts) != 3 or "self" in parts[0]:
            continue
        package = parts[2].strip().split(".")[0]
        totals[package] = totals.get(package, 0.0) + int(parts[0].split(":")[1]) / 1e6
    ranked = sorted(totals.items(), key=lambda kv: -kv[1])
    out = dict(ranked[:top])
    out["others"] = sum(v for _, v in ranked[top:])
    out["total"] = sum(totals.values())
    return out


def _batch_runs(inputs: list[Path], env: dict, tmp: Path, buckets: str | None = None) -> list[dict]:
    """`skeljax batch INPUTS [--buckets B]` with an empty cache, then again (outputs overwritten):
    wall time, the report's rates and the progress lines' first second."""
    runs = []
    extra = [] if buckets is None else ["--buckets", buckets]
    for name in ("first run (empty cache)", "second run (warm cache)"):
        start = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "skeljax", "batch", *map(str, inputs), "-o", str(tmp / "bout"),
                               "--overwrite", *extra], env=env, capture_output=True, text=True, check=False)
        wall = time.perf_counter() - start
        if proc.returncode not in (0, 1):
            raise SystemExit(f"skeljax batch failed:\n{proc.stderr}")
        rep = json.loads((tmp / "bout" / "batch_report.json").read_text())
        runs.append({"run": name if buckets is None else f"`--buckets {buckets}`, {name}", "wall_s": wall, "frames": rep["frames"], "clips": rep["clips"],
                     "frames_per_s": rep["frames_per_second"], "compile_s": rep["compile_seconds"],
                     "frames_per_s_after_compile": rep["frames_per_second_after_compile"],
                     "first_lines": proc.stderr.splitlines()[:3]})
    return runs


def _batch_table(batch: list[dict]) -> str:
    b = [("| `skeljax batch` | wall s | clips | frames | frames/s (refining) | s compiling or loading | "
          "frames/s after that |"), "|---|---:|---:|---:|---:|---:|---:|"]
    for r in batch:
        after = r["frames_per_s_after_compile"]
        wall = r["wall_s"] if "walls" not in r else r["walls"]
        wall = f"{wall:.1f}" if not isinstance(wall, list) else f"{statistics.median(wall):.1f} ({', '.join(f'{w:.1f}' for w in wall)})"
        b.append(f"| {r['run']} | {wall} | {r['clips']} | {r['frames']} | {r['frames_per_s']:.0f} | "
                 f"{r['compile_s']:.1f} | {'–' if after is None else f'{after:.0f}'} |")
    b += ["", "First lines of the first run's log (stderr, not a terminal):", ""]
    b.extend(f"    {line}" for line in batch[0]["first_lines"])
    return "\n".join(b)


def _batch_only(args) -> int:
    import importlib.metadata

    inputs = args.batch or [DEFAULT_DATA / "kinect_v2" / "ntu", DEFAULT_DATA / "kinect_v2" / "labanotation"]
    modes = args.buckets or [None]
    base_name = args.baseline_name or (None if args.baseline is None else args.baseline.name)
    trees = [(None, None)] + ([] if args.baseline is None else [(base_name, args.baseline)])
    rows: dict[tuple, list[dict]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # Rounds alternate the trees and modes; each (round, tree, mode) starts from its own empty
        # cache directory.
        for r in range(args.rounds):
            for t, (name, tree) in enumerate(trees):
                for mode in modes:
                    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", SKELJAX_CACHE_DIR=str(tmp / f"cache{r}_{t}_{mode}"))
                    env.pop("SKELJAX_PROGRAM_CACHE", None)  # the default: on
                    # As an installed package has: bytecode (a session that sets PYTHONDONTWRITEBYTECODE
                    # recompiles skeljax's sources in every process, 0.5-1 s measured under load).
                    env.pop("PYTHONDONTWRITEBYTECODE", None)
                    if tree is not None:  # the other tree's package shadows the installed one
                        env["PYTHONPATH"] = str(tree.resolve())
                    for i, run in enumerate(_batch_runs(inputs, env, tmp, mode)):
                        if name is not None:
                            run["run"] = f"{name}: {run['run']}"
                        rows.setdefault((name, mode, i), []).append(run)
    batch = []
    for runs in rows.values():  # wall: the median over rounds (all listed); the rest from the first round
        batch.append(dict(runs[0], walls=[x["wall_s"] for x in runs], wall_s=statistics.median(x["wall_s"] for x in runs)))

    def median(key):
        return statistics.median(x["wall_s"] for x in rows[key])

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    ml_dtypes = importlib.metadata.version("ml_dtypes")
    text = _batch_table(batch) + f"\n\nml_dtypes {ml_dtypes}. Load average at the end: {load:.1f}."
    runs = ("first run", "second run")
    if len(modes) == 2 and None not in modes:
        a, b = modes
        ratios = [f"{name}: {median((None, a, i)) / median((None, b, i)):.2f}×" for i, name in enumerate(runs)]
        text += f"\n\nWall time, `--buckets {a}` / `--buckets {b}` (medians): " + ", ".join(ratios) + "."
    if args.baseline is not None:
        for mode in modes:
            ratios = [f"{name}: {median((None, mode, i)) / median((base_name, mode, i)):.2f}×" for i, name in enumerate(runs)]
            what = "" if mode is None else f" (`--buckets {mode}`)"
            text += f"\n\nWall time, this tree / {base_name}{what} (medians): " + ", ".join(ratios) + "."
    print(text)
    if not args.no_write:
        args.out.mkdir(parents=True, exist_ok=True)
        meta = {"inputs": [str(i) for i in inputs], "batch": batch, "load_average": load, "ml_dtypes": ml_dtypes,
                "platform": platform.platform(), "cpus": os.cpu_count()}
        (args.out / f"{args.stem}.json").write_text(json.dumps(meta, indent=1))
        (args.out / f"{args.stem}.md").write_text(
            "# `skeljax batch`: first run and a second run\n\n"
            f"Generated by `python benchmarks/cli_startup.py --batch-only{' --buckets ' + ' '.join(modes) if args.buckets else ''}"
            f"{f' --rounds {args.rounds}' if args.rounds != 1 else ''}"
            f"{' --batch ' + ' '.join(map(str, args.batch)) if args.batch else ''}"
            f"{f' --stem {args.stem}' if args.stem != 'cli_startup_batch' else ''}"
            f"{f' --baseline {base_name}' if args.baseline is not None else ''}`: `skeljax batch` of "
            f"{', '.join(Path(i).name for i in inputs)} (float32, default configuration) in a fresh process "
            f"with an empty cache directory, then again with the same directory (outputs overwritten), on "
            f"{os.cpu_count()} CPU cores ({platform.platform()}). One session, side by side.\n\n{text}\n")
        print(f"wrote {args.out / (args.stem + '.md')}")
    return 0


LEAN_PROFILE = r"""
import sys, time
t0 = time.perf_counter()
import jax
t1 = time.perf_counter()
import skeljax, skeljax._cli
from skeljax._cli import _lean
t2 = time.perf_counter()
from skeljax._cache import enable_compilation_cache
from skeljax._programs import program_store
enable_compilation_cache()
warm = _lean.load_config({})
t3 = time.perf_counter()
clips = skeljax.read(sys.argv[1])
t4 = time.perf_counter()
results = _lean.refine_clips(*warm, clips)
t5 = time.perf_counter()
skeljax.write(sys.argv[2], [r.clip for r in results])
t6 = time.perf_counter()
load = program_store().stats.load_seconds
out = {"import jax": t1 - t0, "import skeljax + CLI": t2 - t1,
       "configuration record (+ key: backend, source hash)": t3 - t2, "read": t4 - t3,
       "program load": load, "run + unpack": t5 - t4 - load, "write": t6 - t5, "in-process total": t6 - t0,
       "modules": sorted(m for m in ("equinox", "optimistix", "lineax") if m in sys.modules)}
import json; print("PROFILE" + json.dumps(out))
"""


def _warm_only(args) -> int:
    """First run and warm runs of `skeljax refine` side by side: this checkout's warm path
    (`skeljax._cli._lean`), the same with it off (`SKELJAX_CLI_LEAN=off`: program store only),
    and, with `--baseline DIR`, another checkout's (each tree its own cache). Warm modes
    alternate, `--repeats` rounds."""
    trees = {"this checkout": ROOT}
    if args.baseline is not None:
        trees[f"baseline ({args.baseline_name or args.baseline.name})"] = args.baseline.resolve()
    rows: dict[str, list[float]] = {}
    cpu: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        src = _input(args.file, tmp)
        refine = ["refine", str(src), "-o", str(tmp / "out.npz")]
        modes = []
        for i, (name, tree) in enumerate(trees.items()):
            env = dict(os.environ, OPENBLAS_NUM_THREADS="1", SKELJAX_CACHE_DIR=str(tmp / f"cache{i}"),
                       PYTHONPATH=str(tree))
            env.pop("SKELJAX_PROGRAM_CACHE", None)  # the default: on
            env.pop("SKELJAX_CLI_LEAN", None)
            env.pop("PYTHONDONTWRITEBYTECODE", None)  # as an installed package: bytecode
            rows[f"{name}: first run (empty cache)"] = [_run(refine, env, tree)]
            cpu[f"{name}: first run (empty cache)"] = [_CPU[-1]]
            modes.append((f"{name}: warm cache", env, tree))
            if i == 0:
                modes.append((f"{name}: warm cache, lean path off", dict(env, SKELJAX_CLI_LEAN="off"), tree))
        for name, _, _ in modes:
            rows[name], cpu[name] = [], []
        for _ in range(args.repeats):
            for name, env, tree in modes:
                rows[name].append(_run(refine, env, tree))
                cpu[name].append(_CPU[-1])
        profile = None
        if args.profile:
            proc = subprocess.run([sys.executable, "-c", LEAN_PROFILE, str(src), str(tmp / "p.npz")], env=modes[0][1],
                                  capture_output=True, text=True, check=False, cwd=modes[0][2])
            line = next((x for x in proc.stdout.splitlines() if x.startswith("PROFILE")), None)
            profile = None if line is None else json.loads(line[len("PROFILE"):])
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    base = statistics.median(rows[modes[1][0]]) if len(modes) > 1 else None
    cpu_base = statistics.median(cpu[modes[1][0]]) if len(modes) > 1 else None
    lines = ["| run | wall s (median) | min | max | runs | vs lean path off | CPU s (median) | CPU vs lean path off |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, times in rows.items():
        med, c = statistics.median(times), statistics.median(cpu[name])
        ratio = f"{med / base:.2f}×" if base else "–"
        cpu_ratio = f"{c / cpu_base:.2f}×" if cpu_base else "–"
        lines.append(f"| {name} | {med:.2f} | {min(times):.2f} | {max(times):.2f} | {len(times)} | {ratio} | "
                     f"{c:.2f} | {cpu_ratio} |")
    text = "\n".join(lines)
    if profile:
        text += ("\n\n| stage (one warm run, lean path, in-process) | s |\n|---|---:|\n"
                 + "\n".join(f"| {k} | {v:.2f} |" for k, v in profile.items() if k != "modules")
                 + f"\n\nModules of the solver stack imported on the lean path: {profile['modules'] or 'none'}.")
    text += f"\n\nLoad average at the end: {load:.1f}."
    print(text)
    if not args.no_write:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "cli_startup_warm.json").write_text(json.dumps(
            {"file": src.name, "trees": {k: str(v) for k, v in trees.items()}, "seconds": rows, "cpu_seconds": cpu,
             "profile": profile,
             "load_average": load, "platform": platform.platform(), "cpus": os.cpu_count()}, indent=1))
        (args.out / "cli_startup_warm.md").write_text(
            "# `skeljax refine`: first run and later runs, with and without the lean warm path\n\n"
            f"Generated by `python benchmarks/cli_startup.py --warm-only --repeats {args.repeats}"
            f"{' --baseline …' if args.baseline else ''}`: wall time of a fresh process (`python -m skeljax refine`) "
            f"refining `{src.name}` (float32), launch to exit, on {os.cpu_count()} CPU cores "
            f"({platform.platform()}); one session, the warm modes alternating. `lean path off`: "
            "`SKELJAX_CLI_LEAN=off` (the program store alone, as before the lean path). CPU s: user + system "
            "time of the process (steadier than wall time on a loaded machine; XLA compiles on several threads, "
            "so a first run's CPU exceeds its wall time on a quiet one).\n\n"
            f"{text}\n")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--file", type=Path)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="one run per row (the profile still runs)")
    p.add_argument("--no-profile", dest="profile", action="store_false")
    p.add_argument("--batch", nargs="*", type=Path, default=None,
                   help="also time `skeljax batch` of these inputs (default with no value: the shared NTU and "
                        "Labanotation folders), first run and second run")
    p.add_argument("--buckets", nargs="*", default=None, metavar="MODE",
                   help="with --batch-only: one row pair per `skeljax batch --buckets MODE` (e.g. auto ladder)")
    p.add_argument("--rounds", type=int, default=1, help="with --batch-only: rounds, alternating the --buckets modes")
    p.add_argument("--stem", default="cli_startup_batch", help="with --batch-only: the result files' name")
    p.add_argument("--batch-only", action="store_true",
                   help="only the `skeljax batch` runs (of --batch, default the shared folders): cli_startup_batch.md")
    p.add_argument("--warm-only", action="store_true",
                   help="first run and warm runs of this checkout with and without its lean warm path "
                        "(and of --baseline), --repeats alternating rounds: cli_startup_warm.md")
    p.add_argument("--baseline", type=Path, default=None,
                   help="with --warm-only or --batch-only: another revision's source tree (a folder holding its "
                        "`skeljax` package), timed side by side (its own cache)")
    p.add_argument("--baseline-name", default=None, help="how the tables name --baseline (default: its folder)")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    p.add_argument("--no-write", action="store_true")
    args = p.parse_args(argv)
    if args.batch_only:
        return _batch_only(args)
    if args.warm_only:
        return _warm_only(args)
    repeats = 1 if args.quick else args.repeats
    profiles = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        src = _input(args.file, tmp)
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", SKELJAX_CACHE_DIR=str(tmp / "cache"))
        env.pop("SKELJAX_PROGRAM_CACHE", None)  # the default: on
        # As an installed package has: bytecode (a session that sets PYTHONDONTWRITEBYTECODE recompiles
        # skeljax's sources in every process, 0.5-1 s measured under load).
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        jax_only = dict(env, SKELJAX_PROGRAM_CACHE="off")
        refine = ["refine", str(src), "-o", str(tmp / "out.npz")]
        rows = {"no cache": [], "cold cache": [], "warm, JAX cache only": [], "warm cache": [],
                "JAX cache warm, store empty": [], "warm cache, after that": []}
        for _ in range(repeats):
            rows["no cache"].append(_run(["--no-cache", *refine], env))
        rows["cold cache"].append(_run(refine, env))
        _run(refine, jax_only)  # JAX's cache entry of the plain jitted program (another name)
        for _ in range(repeats):
            rows["warm, JAX cache only"].append(_run(refine, jax_only))
            rows["warm cache"].append(_run(refine, env))
        for entry in (tmp / "cache" / "programs").glob("*.bin"):
            entry.unlink()
        rows["JAX cache warm, store empty"].append(_run(refine, env))
        rows["warm cache, after that"].append(_run(refine, env))
        if args.profile:
            profiles["JAX cache only"] = _profile(src, jax_only, tmp)
            profiles["JAX cache + program store"] = _profile(src, env, tmp)
        batch = None
        if args.batch is not None:
            inputs = args.batch or [DEFAULT_DATA / "kinect_v2" / "ntu", DEFAULT_DATA / "kinect_v2" / "labanotation"]
            batch = _batch_runs(inputs, dict(env, SKELJAX_CACHE_DIR=str(tmp / "batch_cache")), tmp)
        imports = {"ml_dtypes": _import_seconds("ml_dtypes", env), "jax": _import_seconds("jax", env)}
        breakdown = _import_breakdown(env)
        entries = sum(1 for _ in (tmp / "cache").rglob("*") if _.is_file())
    base = statistics.median(rows["no cache"])
    table = [
        "| run | wall s (median) | runs | vs no cache |",
        "|---|---:|---:|---:|",
    ]
    for name, times in rows.items():
        med = statistics.median(times)
        table.append(f"| {name} | {med:.2f} | {len(times)} | {med / base:.2f}× |")
    text = "\n".join(table)
    import importlib.metadata

    ml_dtypes = importlib.metadata.version("ml_dtypes")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    if profiles:
        names = list(profiles)
        prof = ["| stage (one warm run) | " + " | ".join(f"{n}, s" for n in names) + " |",
                "|---|" + "---:|" * len(names)]
        for stage in profiles[names[0]]:
            prof.append(f"| {stage} | " + " | ".join(f"{profiles[n][stage]:.2f}" for n in names) + " |")
        text += "\n\n" + "\n".join(prof)
    text += ("\n\n| `import skeljax._cli` (`-X importtime`, self times) | s |\n|---|---:|\n"
             + "\n".join(f"| {name} | {sec:.2f} |" for name, sec in breakdown.items()))
    if batch:
        text += "\n\n" + _batch_table(batch)
    text += (f"\n\nImport alone in a fresh process: ml_dtypes {ml_dtypes} {imports['ml_dtypes']:.2f} s, "
             f"jax {imports['jax']:.2f} s. Load average at the end: {load:.1f}.")
    print(f"skeljax refine {src.name}\n{text}\ncache entries: {entries}")
    if not args.no_write:
        import jax

        args.out.mkdir(parents=True, exist_ok=True)
        meta = {
            "file": src.name, "repeats": repeats, "seconds": rows, "cache_entries": entries,
            "profile": profiles, "batch": batch, "import_seconds": imports, "import_breakdown": breakdown, "ml_dtypes": ml_dtypes, "load_average": load,
            "platform": platform.platform(), "cpus": os.cpu_count(), "jax": jax.__version__,
        }
        stem = "cli_startup_quick" if args.quick else "cli_startup"  # a quick run never replaces the full results
        (args.out / f"{stem}.json").write_text(json.dumps(meta, indent=1))
        (args.out / f"{stem}.md").write_text(
            "# `skeljax refine`: first run and later runs\n\n"
            f"Generated by `python benchmarks/cli_startup.py{' --quick' if args.quick else ''}`: wall time of a fresh process refining "
            f"`{src.name}` (float32), launch to exit, on {os.cpu_count()} CPU cores "
            f"({platform.platform()}), jax {jax.__version__}. One session, side by side.\n\n"
            f"{text}\n\nFiles in the cache after the runs (JAX's entries and the program store's): {entries}.\n"
        )
        print(f"wrote {args.out / (stem + '.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
