"""An alternative to the program store measured: `jax.export` (StableHLO) + JAX's compilation cache.

`jax.export` keeps the traced and lowered program (StableHLO, not an executable); a new process
deserialises it, and calling it lowers a one-op wrapper and compiles it, which JAX's persistent
cache serves. That skips tracing skeljax's code without serialising an executable. Each mode is a
fresh process on a warm cache directory (`refine_arrays` of one recording, float32):

- `trace (JAX cache)`: `refine_arrays` jitted as usual (the default before the store);
- `jax.export + JAX cache`: the exported program deserialised and called;
- `program store`: the executable loaded (`skeljax/_programs.py`).

Reported: the first call (load/trace + compile or cache retrieval + solve) and a second call
(the solve alone). Run: `python lab/program_export.py [--file F] [--repeats 2]`.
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
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT.parent / "shared" / "data" / "kinect_v2" / "ntu" / "S001C001P001R001A011.skeleton"

CHILD = r"""
import json, os, pickle, sys, time
import equinox as eqx, jax, numpy as np
import skeljax
from skeljax._cache import enable_compilation_cache
from skeljax._programs import ProgramStore, program_key, _fill, _template
from skeljax._refine import clip_arrays, refine_arrays
mode, src, work = sys.argv[1], sys.argv[2], sys.argv[3]
enable_compilation_cache()
clip = skeljax.read(src)[0]
config, topology = skeljax.RefineConfig(), clip.topology
arrays = clip_arrays(clip, dtype=np.float32)
args = (arrays, config, topology)
dynamic, static = eqx.partition(args, eqx.is_array)
leaves, treedef = jax.tree.flatten(dynamic)
def flat(*xs):
    return jax.tree.leaves(eqx.filter(refine_arrays(*eqx.combine(jax.tree.unflatten(treedef, xs), static)), eqx.is_array))
path = os.path.join(work, "exported.bin")
t0 = time.perf_counter()
if mode == "export-save":
    exported = jax.export.export(jax.jit(flat))(*leaves)
    with open(path, "wb") as f:
        f.write(exported.serialize())
    call = jax.jit(exported.call)
    out = call(*leaves)
elif mode == "export":
    with open(path, "rb") as f:
        exported = jax.export.deserialize(bytearray(f.read()))
    call = jax.jit(exported.call)
    out = call(*leaves)
elif mode == "trace":
    call = lambda *xs: refine_arrays(*args)
    out = call()
else:
    store = ProgramStore(os.path.join(work, "programs"))
    program = store.get(program_key("refine_arrays", *args), refine_arrays, *args)
    call = lambda *xs: program(*args)
    out = call()
jax.block_until_ready(out)
t1 = time.perf_counter()
jax.block_until_ready(call(*leaves))
t2 = time.perf_counter()
print("RESULT" + json.dumps({"first": t1 - t0, "again": t2 - t1}))
"""


def _child(mode: str, src: Path, work: Path, env: dict) -> dict:
    proc = subprocess.run([sys.executable, "-c", CHILD, mode, str(src), str(work)], env=env, capture_output=True,
                          text=True, check=False)
    line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULT")), None)
    if line is None:
        raise SystemExit(f"{mode} failed:\n{proc.stderr[-3000:]}")
    return json.loads(line[len("RESULT"):])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--file", type=Path, default=DEFAULT)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", type=Path, default=ROOT / "lab" / "results")
    args = parser.parse_args()
    rows: dict[str, list[dict]] = {"trace (JAX cache)": [], "jax.export + JAX cache": [], "program store": []}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", SKELJAX_CACHE_DIR=str(work / "cache"),
                   PYTHONPATH=str(ROOT))
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        for mode in ("trace", "export-save", "store"):  # fill the caches (compile each once)
            _child(mode, args.file, work, env)
        for _ in range(args.repeats):  # side by side, alternating
            rows["trace (JAX cache)"].append(_child("trace", args.file, work, env))
            rows["jax.export + JAX cache"].append(_child("export", args.file, work, env))
            rows["program store"].append(_child("store", args.file, work, env))
    load = os.getloadavg()[0]
    lines = ["| mode (fresh process, warm cache) | first call s (median) | second call s | runs |", "|---|---:|---:|---:|"]
    for name, runs in rows.items():
        lines.append(f"| {name} | {statistics.median(r['first'] for r in runs):.2f} | "
                     f"{statistics.median(r['again'] for r in runs):.2f} | {len(runs)} |")
    text = "\n".join(lines) + f"\n\nLoad average at the end: {load:.1f}."
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "program_export.json").write_text(json.dumps({"file": args.file.name, "rows": rows, "load_average": load,
                                                              "platform": platform.platform()}, indent=1) + "\n")
    (args.out / "program_export.md").write_text(
        "# Loading `refine_arrays` in a new process: tracing, `jax.export`, the program store\n\n"
        f"Generated by `python lab/program_export.py`: `{args.file.name}` (float32), each run a fresh "
        f"process on a warm cache, modes alternating, on {os.cpu_count()} CPU cores ({platform.platform()}).\n\n"
        + text + "\n")


if __name__ == "__main__":
    main()
