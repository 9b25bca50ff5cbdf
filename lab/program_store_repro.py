"""Why a loaded executable failed at run time ("Function … not found"), reproduced in fresh processes.

The program store (`skeljax/_programs.py`) saves executables with
`jax.experimental.serialize_executable`. In the merged test suite a loaded one failed at run time
on XLA:CPU with `NOT_FOUND: Function broadcast_add_fusion not found`. Each case below runs in a
fresh interpreter (a tiny jitted function with a broadcast, a reduction and an elementwise op) and
reports whether the executable, once loaded, runs:

- `fresh compile → save → new process loads`: the store's intended use;
- `loaded into a process that compiled other programs first`: the suspected trigger;
- `the same entry loaded twice in one process`;
- `deserialised, serialised again, loaded`: one process, no JAX cache;
- `JAX cache hit → save → new process loads`: JAX's persistent compilation cache serves the
  compilation (an executable it deserialised), which is then serialised;
- `ProgramStore, JAX cache warm, without the fix` / `with the fix`: the store itself.

Run: `python lab/program_store_repro.py [--out lab/results]` (a few seconds).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

COMMON = r"""
import os, pickle, sys
import numpy as np, jax, jax.numpy as jnp
from jax.experimental import serialize_executable as se
work = sys.argv[1]
def jax_cache():
    jax.config.update("jax_compilation_cache_dir", os.path.join(work, "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
def f(x, y):
    return jnp.sin(x[:, None] + y[None, :]).sum() + (x * 2).sum()
def g(a, b):
    return jnp.cos(a[:, None] * b[None, :]).sum(0) + a.sum()
x, y = np.linspace(0, 1, 7), np.arange(5.0)
def save(compiled, name):
    blob = se.serialize(compiled)
    with open(os.path.join(work, name), "wb") as fh:
        pickle.dump(blob, fh)
    return len(blob[0])
def load(name):
    with open(os.path.join(work, name), "rb") as fh:
        return se.deserialize_and_load(*pickle.load(fh))
def check(compiled):
    try:
        out = float(compiled(x, y))
    except Exception as e:  # noqa: BLE001
        print("RESULT", "fails:", str(e).splitlines()[0]); return
    print("RESULT", "runs" if abs(out - float(jax.jit(f)(x, y))) < 1e-9 else "wrong result")
"""

# Each case: the steps, each a fresh process (the last one prints RESULT).
CASES = {
    "fresh compile → save → new process loads": [
        "print('SIZE', save(jax.jit(f).lower(x, y).compile(), 'f.bin'))",
        "check(load('f.bin'))",
    ],
    "loaded into a process that compiled other programs first": [
        "save(jax.jit(f).lower(x, y).compile(), 'f.bin')",
        "jax.jit(g)(x, y).block_until_ready(); jax.jit(f)(x + 1, y).block_until_ready(); check(load('f.bin'))",
    ],
    "the same entry loaded twice in one process": [
        "save(jax.jit(f).lower(x, y).compile(), 'f.bin')",
        "a = load('f.bin'); a(x, y); check(load('f.bin'))",
    ],
    "deserialised, serialised again, loaded": [
        "c = jax.jit(f).lower(x, y).compile(); save(c, 'f.bin'); print('SIZE', save(load('f.bin'), 'f2.bin')); check(load('f2.bin'))",
    ],
    "JAX cache hit → save → new process loads": [
        "jax_cache(); jax.jit(f).lower(x, y).compile()",  # fills JAX's cache
        "jax_cache(); print('SIZE', save(jax.jit(f).lower(x, y).compile(), 'f.bin'))",  # a hit
        "check(load('f.bin'))",
    ],
}
STORE = r"""
from skeljax import _programs
from skeljax._programs import ProgramStore, program_key
jax_cache()
if sys.argv[2] == "nofix":
    plain = _programs.compile_program
    _programs.compile_program = lambda fn, *a, fresh=False: plain(fn, *a)
store = ProgramStore(os.path.join(work, "programs"))
program = store.get(program_key("f", x, y), f, x, y)
if sys.argv[3] == "load":
    try:
        out = float(program(x, y))
    except Exception as e:  # noqa: BLE001
        print("RESULT", "fails:", str(e).splitlines()[0]); raise SystemExit
    ok = abs(out - float(jax.jit(f)(x, y))) < 1e-9
    if store.stats.rejected:
        print("RESULT", f"fails at run time (the store recompiled: rejected={store.stats.rejected})")
    else:
        print("RESULT", "runs" if ok and store.stats.loaded == 1 else f"not loaded: {store.stats}")
"""


def _step(code: str, work: Path, *argv: str) -> str:
    env = dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-c", COMMON + code, str(work), *argv], env=env, capture_output=True,
                          text=True, check=False)
    if proc.returncode != 0:
        return "fails: " + (proc.stderr.strip().splitlines() or ["?"])[-1]
    return proc.stdout


def _case(steps: list[tuple[str, tuple[str, ...]]]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        sizes, result = [], "?"
        for code, argv in steps:
            out = _step(code, Path(tmp), *argv)
            for line in out.splitlines():
                if line.startswith("SIZE "):
                    sizes.append(int(line.split()[1]))
                if line.startswith("RESULT "):
                    result = line[len("RESULT "):]
            if out.startswith("fails: "):
                result = out
    return {"result": result, "payload_bytes": sizes}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "lab" / "results")
    args = parser.parse_args()
    import jax

    rows = {name: _case([(code, ()) for code in steps]) for name, steps in CASES.items()}
    for label, mode in (("ProgramStore, JAX cache warm, without the fix", "nofix"),
                        ("ProgramStore, JAX cache warm, with the fix", "fix")):
        rows[label] = _case([
            (STORE.replace('program_key("f"', 'program_key("f0"'), (mode, "save")),  # fills JAX's cache
            (STORE, (mode, "save")),  # a new store, JAX's cache warm: a hit
            (STORE, (mode, "load")),  # a new process loads that entry
        ])
    width = max(map(len, rows))
    for name, row in rows.items():
        print(f"{name:<{width}}  {row['result']}")
    args.out.mkdir(parents=True, exist_ok=True)
    meta = {"jax": jax.__version__, "platform": platform.platform(), "backend": jax.default_backend()}
    (args.out / "program_store_repro.json").write_text(json.dumps({"meta": meta, "cases": rows}, indent=1) + "\n")
    lines = [
        "# Program store: when a loaded executable fails at run time",
        "",
        (f"Generated by `python lab/program_store_repro.py`: each case in fresh processes, jax "
         f"{meta['jax']} ({meta['backend']}), {meta['platform']}."),
        "",
        "| case | the loaded executable | serialised bytes |",
        "|---|---|---:|",
    ]
    for name, row in rows.items():
        lines.append(f"| {name} | {row['result']} | {', '.join(map(str, row['payload_bytes'])) or '–'} |")
    lines += [
        "",
        ("Serialising an executable that was itself deserialised drops kernels on XLA:CPU (a smaller "
        "payload; the copy loads, then fails at run time). JAX's persistent compilation cache hands back "
        "such an executable on a hit, so a store entry written by a process whose compilation JAX's cache "
        "served was broken. Compiling other programs first, or loading twice, is harmless. The fix: the "
        "store saves only a fresh compilation (on a JAX cache hit it compiles once more with that cache "
        "bypassed)."),
    ]
    (args.out / "program_store_repro.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
