"""`skeljax stream IN -o OUT`: replay a recording through the online refinement as if live."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from ._common import EXIT_OK, add_config_args, add_io_args, add_units_arg, config_from_args, read_clips, write_options


def _timeline(clips):
    """`[(time, {body: (positions, states)})]` over every body's frames in capture-time order;
    frames where a body has no finite joint are left out (the stream sees them as dropped)."""
    import numpy as np

    events: dict[float, dict] = {}
    for k, clip in enumerate(clips):
        seen = np.isfinite(clip.positions).all(axis=-1).any(axis=-1)
        for i in np.flatnonzero(seen):
            t = round(float(clip.times[i]), 9)
            events.setdefault(t, {})[k] = (clip.positions[i], clip.states[i])
    return sorted(events.items(), key=lambda e: e[0])


def latency_line(latencies_s, frames: int, bodies: int, warmup: int) -> str:
    """The one line `stream` ends with: per-frame latency after warm-up and the frames processed."""
    import numpy as np

    lat = 1e3 * np.asarray(latencies_s[warmup:], dtype=float)
    if lat.size == 0:
        return f"latency: no frames after the {warmup}-frame warm-up; {frames} frames processed ({bodies} bodies)"
    p50, p99, mx = np.percentile(lat, 50), np.percentile(lat, 99), lat.max()
    return (f"latency per frame after a {warmup}-frame warm-up: p50 {p50:.2f} ms, p99 {p99:.2f} ms, "
            f"max {mx:.2f} ms; {frames} frames processed ({bodies} bodies)")


def run(args) -> int:
    import numpy as np

    from .. import write
    from .._errors import InputError
    from .._io._registry import check_writable
    from .._stream import MultiStream, StreamOptions

    config = config_from_args(args)
    fmt = check_writable(args.output, args.output_format)
    units = write_options(args, fmt, args.output)
    clips = read_clips(args.input, args.format, args.topology)
    topo, fps = clips[0].topology, clips[0].fps
    if any(c.topology != topo for c in clips):
        raise InputError("bodies with different topologies cannot share one stream", path=args.input)
    try:
        options = StreamOptions(delay=args.delay, window=args.window, max_steps=args.steps, max_gap=args.max_gap,
                                prediction_scale=args.prediction_scale, length_bins=args.length_bins)
    except ValueError as e:
        raise InputError(f"invalid stream options: {e}", path=args.input) from None
    server = None
    if args.serve:
        from .._foxglove import LiveView

        server = LiveView(topo, args.serve)
    streams = MultiStream(topo, config, options, fps=fps, forget_after=args.forget_after)
    timeline = _timeline(clips)
    out = {k: np.full(c.positions.shape, np.nan) for k, c in enumerate(clips)}
    reliable = {k: np.zeros(c.positions.shape[:2], bool) for k, c in enumerate(clips)}
    times = {k: np.asarray(c.times, dtype=np.float64) for k, c in enumerate(clips)}

    def take(results):
        for body, frame in results:  # an output frame goes to the input frame nearest in time
            ts = times[body]
            i = int(np.clip(np.searchsorted(ts, frame.timestamp), 1, len(ts) - 1)) if len(ts) > 1 else 0
            i = i - 1 if len(ts) > 1 and abs(ts[i - 1] - frame.timestamp) <= abs(ts[i] - frame.timestamp) else i
            if abs(ts[i] - frame.timestamp) < 0.5 / fps:
                out[body][i] = frame.positions
                reliable[body][i] = frame.reliable
            if server is not None:
                server.refined(body, frame)

    latencies = []
    wall0, t0 = time.perf_counter(), timeline[0][0] if timeline else 0.0
    print(f"stream: {len(clips)} bodies, {len(timeline)} frames at {fps:g} fps, delay {options.delay}, "
          f"window {options.frames} frames, {options.steps} solver steps per frame"
          + (" (paced by timestamps)" if args.realtime else ""), flush=True)
    if timeline:
        # The first push compiles (seconds) or loads the program: say so at once, on stderr so
        # that stdout is the same either way (as `skeljax refine`'s compile line).
        print("stream: preparing the per-frame program before the first frame (compiled on a machine's "
              "first run, loaded from the cache after)…", file=sys.stderr, flush=True)
    for t, bodies in timeline:
        if args.realtime:
            wait = (t - t0) - (time.perf_counter() - wall0)
            if wait > 0:
                time.sleep(wait)
        if server is not None:
            for body, (pos, _) in bodies.items():
                server.raw(body, t, pos)
        start = time.perf_counter()
        results = streams.push(bodies, t)
        latencies.append(time.perf_counter() - start)
        take(results)
    take(streams.flush())
    refined = []
    for k, clip in enumerate(clips):
        stream_k = streams.streams.get(k)
        lengths = None
        if stream_k is not None:
            lengths = stream_k.reference_lengths[np.asarray(topo.bone_group, dtype=np.intp)]
        refined.append(clip.replace(positions=out[k], reliable=reliable[k], bone_lengths=lengths))
    options_out = {"raw": clips} if fmt.writes_raw else {}
    options_out.update(units)
    line = latency_line(latencies, len(timeline), len(clips), warmup=min(options.frames, len(latencies) - 1))
    if fmt.read_metadata is not None:  # NPZ keys, skeljax CSV comment lines, an MCAP record
        from .. import __version__
        from .._config import to_dict

        options_out["metadata"] = {
            "config": config.to_json(), "skeljax_version": __version__,
            "stream": json.dumps({"options": to_dict(options), "latency": line}),
        }
    write(args.output, refined, format=fmt.name, **options_out)
    print(f"wrote {args.output}")
    if server is not None:
        server.close()
    print(line)
    return EXIT_OK


def register_parser(sub) -> None:
    p = sub.add_parser("stream", help="replay a recording through the online (live) refinement")
    p.add_argument("input", type=Path)
    p.add_argument("-o", "--output", type=Path, required=True, help="output file (.npz, .mcap, .csv, .trc, .c3d, ...)")
    add_io_args(p)
    p.add_argument("--output-format", help="output format (default: from the output extension)")
    add_units_arg(p)
    p.add_argument("--delay", type=int, default=3, help="frames between input and output (default 3, as the paper; 0 allowed)")
    p.add_argument("--window", type=int, default=None, help="frames per fixed-lag solve (default delay + 13)")
    p.add_argument("--steps", type=int, default=None,
                   help="solver steps per frame, warm-started (default: the window solver's, 3 Gauss-Newton steps; "
                        "fewer: faster, less accurate; "
                        "--max-steps is the offline cap and is not used here)")
    p.add_argument("--max-gap", dest="max_gap", type=int, default=10,
                   help="dropped frames up to this many are filled in; a longer gap restarts the window (default 10)")
    p.add_argument("--prediction-scale", dest="prediction_scale", type=float, default=0.0,
                   help="weight of the prediction term in the window solve, relative to the configuration's "
                        "(default 0: left out, which measured best online; 1: as offline)")
    p.add_argument("--length-bins", dest="length_bins", type=int, default=160,
                   help="bins per bone group of the running length histogram the reference lengths come from "
                        "(default 160; 0: the earlier running mean, settled after the first frames)")
    p.add_argument("--forget-after", dest="forget_after", type=float, default=1.0,
                   help="seconds a body may be unseen before its stream is closed (default 1)")
    p.add_argument("--realtime", action="store_true", help="pace the replay by the timestamps (default: as fast as possible)")
    p.add_argument("--serve", nargs="?", const="127.0.0.1:8765", default=None, metavar="HOST:PORT",
                   help="publish raw and refined skeletons on a Foxglove WebSocket server (extra skeljax[live]; "
                        "default 127.0.0.1:8765)")
    add_config_args(p)
    p.set_defaults(func=run)
