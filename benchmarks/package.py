"""Package benchmark: one synthetic subject of 135,000 frames into every format, and back.

Each format is written (and read back) in a child process of its own, at the full length and
at a shorter one (``--small``, a tenth by default), so each child's peak memory belongs to one
writer: the growth from the short to the full length shows whether memory is flat in the number
of frames. USD streams through value clips (``--clip-frames`` frames a clip, packaged into one
``.usdz``; see :mod:`anonymizer.package.usd_shard`). Frames come from
:mod:`anonymizer.package.synthetic` in batches of 1024, as the package stage feeds them.

The last line printed is one JSON object::

    {"frames": .., "write_s": {"mcap": .., "usd": .., "parquet": .., "bvh": .., "gltf": ..},
     "bytes": {...}, "bytes_per_frame": {...}, "load_s": {...}, "peak_rss_mb": ..,
     "rss_mb": {"<format>": {"<small>": .., "<frames>": ..}}, "rss_growth_mb": {"<format>": ..},
     "setup_rss_mb": {...}}

``rss_mb`` is each child's peak resident memory; ``setup_rss_mb`` its peak before the first
frame (imports, the body model's rig). ``load_s``: MCAP and Parquet read into arrays (MCAP with
every CRC checked), USD opened with every animation sample read, BVH parsed, GLB parsed with
every accessor read.

    .venv/bin/python benchmarks/package.py [--frames 135000] [--small 20000] [--formats usd,bvh]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

FORMATS = ("mcap", "usd", "parquet", "bvh", "gltf")
SUFFIX = {"mcap": ".mcap", "usd": ".usdz", "parquet": ".parquet", "bvh": ".bvh", "gltf": ".glb"}


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _load(fmt: str, path: Path) -> None:
    if fmt == "mcap":
        from anonymizer.package.mcap_shard import read_session_mcap

        read_session_mcap(path)
    elif fmt == "parquet":
        import pyarrow.parquet as pq

        from anonymizer.release.reader import ARRAY_FIELDS, _column_array

        table = pq.read_table(str(path), columns=list(ARRAY_FIELDS))
        {name: _column_array(table.column(name), dtype) for name, dtype in ARRAY_FIELDS.items()}
    elif fmt == "usd":
        from pxr import Usd, UsdSkel

        stage = Usd.Stage.Open(str(path))
        rotations = UsdSkel.Animation(stage.GetPrimAtPath("/Subject/Motion")).GetRotationsAttr()
        for time_code in rotations.GetTimeSamples():
            rotations.Get(time_code)
    elif fmt == "bvh":
        from anonymizer.package.bvh import read_bvh

        read_bvh(path)
    elif fmt == "gltf":
        from anonymizer.package.gltf import read_accessor, read_glb

        glb = read_glb(path)
        for index in range(len(glb.document["accessors"])):
            read_accessor(path, glb, index)


def child(fmt: str, frames: int, out: Path, load: bool) -> dict:
    """Write one format in this process; report times, size and peak memory."""
    import torch

    from anonymizer.package.bvh import SessionBvhWriter
    from anonymizer.package.gltf import SessionGltfWriter
    from anonymizer.package.mcap_shard import SessionMcapWriter
    from anonymizer.package.parquet_shard import SessionParquetWriter
    from anonymizer.package.synthetic import synthetic_batches, synthetic_session
    from anonymizer.package.usd_shard import SessionUsdWriter

    info = synthetic_session(frames)
    args: tuple = (info,)
    if fmt in ("usd", "bvh", "gltf"):
        from anonymizer.body.anny_model import AnnyBody
        from anonymizer.package.rig import SkeletonRig

        rig = SkeletonRig.from_anny(AnnyBody(dtype=torch.float64), info.phenotype, info.pose_bones)
        args = (info, rig)
    writer_type = {"mcap": SessionMcapWriter, "usd": SessionUsdWriter, "parquet": SessionParquetWriter,
                   "bvh": SessionBvhWriter, "gltf": SessionGltfWriter}[fmt]
    path = out / f"{fmt}-{frames}{SUFFIX[fmt]}"
    batches = synthetic_batches(info)
    first = next(batches)
    setup_mb = _peak_mb()
    started = time.perf_counter()
    with writer_type(path, *args) as writer:
        writer.write(first)
        for batch in batches:
            writer.write(batch)
    write_s = time.perf_counter() - started
    result = {"write_s": write_s, "bytes": path.stat().st_size, "setup_rss_mb": setup_mb, "rss_mb": _peak_mb()}
    if load:
        started = time.perf_counter()
        _load(fmt, path)
        result["load_s"] = time.perf_counter() - started
    path.unlink()
    return result


def _synthesis_seconds(frames: int) -> float:
    from anonymizer.package.synthetic import synthetic_batches, synthetic_session

    started = time.perf_counter()
    for _ in synthetic_batches(synthetic_session(frames)):
        pass
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=135_000)
    parser.add_argument("--small", type=int, default=None, help="the shorter length (default: frames / 10)")
    parser.add_argument("--formats", default=",".join(FORMATS), help="comma-separated subset of " + ",".join(FORMATS))
    parser.add_argument("--child", nargs=3, metavar=("FORMAT", "FRAMES", "OUT"), help=argparse.SUPPRESS)
    parser.add_argument("--load", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        fmt, frames, out = args.child
        print(json.dumps(child(fmt, int(frames), Path(out), args.load)))
        return

    sizes = (args.small or args.frames // 10, args.frames)
    wanted = [f for f in args.formats.split(",") if f]
    unknown = sorted(set(wanted) - set(FORMATS))
    if unknown:
        parser.error(f"unknown formats {unknown}")
    report: dict = {"frames": args.frames, "write_s": {}, "bytes": {}, "bytes_per_frame": {}, "load_s": {},
                    "rss_mb": {}, "setup_rss_mb": {}, "synthesis_s": _synthesis_seconds(args.frames)}
    with tempfile.TemporaryDirectory(prefix="package-bench-") as tmp:
        for fmt in wanted:
            report["rss_mb"][fmt] = {}
            for frames in sizes:
                command = [sys.executable, __file__, "--child", fmt, str(frames), tmp] + (["--load"] if frames == args.frames else [])
                done = subprocess.run(command, check=True, capture_output=True, text=True)
                result = json.loads(done.stdout.strip().splitlines()[-1])
                report["rss_mb"][fmt][str(frames)] = round(result["rss_mb"], 1)
                if frames == args.frames:
                    report["write_s"][fmt] = round(result["write_s"], 2)
                    report["bytes"][fmt] = result["bytes"]
                    report["bytes_per_frame"][fmt] = round(result["bytes"] / frames, 1)
                    report["load_s"][fmt] = round(result["load_s"], 2)
                    report["setup_rss_mb"][fmt] = round(result["setup_rss_mb"], 1)
                print(f"{fmt:8s} {frames:>7d} frames: {json.dumps(result)}", flush=True)
    report["synthesis_s"] = round(report["synthesis_s"], 2)
    report["peak_rss_mb"] = max(v for per in report["rss_mb"].values() for v in per.values())
    report["rss_growth_mb"] = {f: round(per[str(sizes[1])] - per[str(sizes[0])], 1) for f, per in report["rss_mb"].items()}
    print(json.dumps(report))


if __name__ == "__main__":
    main()
