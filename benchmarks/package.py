"""Package benchmark: one synthetic subject of 135,000 frames into every format, and back.

Each format is written (and read back) in a child process of its own, at the full length and
at a shorter one (``--small``, a tenth by default), so each child's peak memory belongs to one
writer: the growth from the short to the full length shows whether memory is flat in the number
of frames. USD streams through value clips (``--clip-frames`` frames a clip, packaged into one
``.usdz``; see :mod:`anonymizer.package.usd_shard`). Frames come from
:mod:`anonymizer.demo.sessions` in batches of 1024, as the package stage feeds them.

The last line printed is one JSON object::

    {"frames": .., "write_s": {"mcap": .., "usd": .., "parquet": .., "bvh": .., "gltf": ..},
     "bytes": {...}, "bytes_per_frame": {...}, "load_s": {...}, "peak_rss_mb": ..,
     "rss_mb": {"<format>": {"<small>": .., "<frames>": ..}}, "rss_growth_mb": {"<format>": ..},
     "setup_rss_mb": {...}, "mcap_mesh": {...}, "reader": {...}}

``rss_mb`` is each child's peak resident memory; ``setup_rss_mb`` its peak before the first
frame (imports, the body model's rig). ``load_s``: MCAP and Parquet read into arrays (MCAP with
every CRC checked), USD opened with every animation sample read, BVH parsed, GLB parsed with
every accessor read.

    .venv/bin/python benchmarks/package.py [--frames 135000] [--small 20000] [--formats usd,bvh]
    .venv/bin/python benchmarks/package.py --reader-only [--reader-frames 3000]

``mcap_mesh``: one demo-sized session (``--mesh-frames``, 100 frames: the demo's 4 s at 25 fps)
written as an MCAP shard without and with the Foxglove scene's posed mesh (``/scene/mesh``, one
embedded GLB a frame): bytes, bytes a frame the mesh adds, write and load (every CRC) seconds.

``reader`` (also printed alone with ``--reader-only``): the light reader's install
(``reader/``: numpy, pyarrow and ``anonymizer-reader`` in a fresh venv) and its size against the
project venv's, and the size of ``anonymizer-reader[meshes]`` (what that extra declares, with
what it requires: torch, anny, pydantic); ``import anonymizer.release`` in a fresh interpreter (best of three) there and
in the project venv; and the load of one session of a release of ``--reader-frames`` frames per
format through the reader (Parquet arrays, the .npz, the MCAP shard) or the format's own parser.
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

FORMATS = ("mcap", "usd", "parquet", "bvh", "gltf", "npz")
SUFFIX = {"mcap": ".mcap", "usd": ".usdz", "parquet": ".parquet", "bvh": ".bvh", "gltf": ".glb", "npz": ".npz"}
REPO = Path(__file__).resolve().parents[1]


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
    elif fmt == "npz":
        import numpy as np

        with np.load(path, allow_pickle=False) as npz:
            {name: npz[name] for name in npz.files}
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
    from anonymizer.package.npz import SessionNpzWriter
    from anonymizer.package.parquet_shard import SessionParquetWriter
    from anonymizer.demo.sessions import synthetic_batches, synthetic_session
    from anonymizer.package.usd_shard import SessionUsdWriter

    info = synthetic_session(frames)
    args: tuple = (info,)
    if fmt in ("usd", "bvh", "gltf"):
        from anonymizer.body.registry import load_body_model
        from anonymizer.package.rig import SkeletonRig

        rig = SkeletonRig.from_anny(load_body_model("anny", dtype=torch.float64), info.phenotype, info.pose_bones)
        args = (info, rig)
    writer_type = {"mcap": SessionMcapWriter, "usd": SessionUsdWriter, "parquet": SessionParquetWriter,
                   "bvh": SessionBvhWriter, "gltf": SessionGltfWriter, "npz": SessionNpzWriter}[fmt]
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


def mcap_mesh_report(frames: int, fps: float = 25.0) -> dict:
    """An MCAP shard of ``frames`` frames without and with the scene's mesh: size and times."""
    import torch

    from anonymizer.body.registry import load_body_model
    from anonymizer.package.mcap_shard import SessionMcapWriter, read_session_mcap
    from anonymizer.package.rig import SkeletonRig
    from anonymizer.demo.sessions import synthetic_batches, synthetic_session

    info = synthetic_session(frames, fps=fps)
    rig = SkeletonRig.from_anny(load_body_model("anny", dtype=torch.float64), info.phenotype, info.pose_bones)
    report: dict = {"frames": frames, "bytes": {}, "write_s": {}, "load_s": {}}
    with tempfile.TemporaryDirectory(prefix="mcap-mesh-bench-") as tmp:
        for name, with_rig in (("without", None), ("with", rig)):
            path = Path(tmp) / f"{name}.mcap"
            started = time.perf_counter()
            with SessionMcapWriter(path, info, rig=with_rig) as writer:
                for batch in synthetic_batches(info):
                    writer.write(batch)
            report["write_s"][name] = round(time.perf_counter() - started, 3)
            report["bytes"][name] = path.stat().st_size
            report["load_s"][name] = _timed(lambda: read_session_mcap(path))
    report["mesh_bytes_per_frame"] = round((report["bytes"]["with"] - report["bytes"]["without"]) / frames)
    return report


def _synthesis_seconds(frames: int) -> float:
    from anonymizer.demo.sessions import synthetic_batches, synthetic_session

    started = time.perf_counter()
    for _ in synthetic_batches(synthetic_session(frames)):
        pass
    return time.perf_counter() - started


def _du(path: Path) -> int:
    """Bytes of the files under ``path``, following links (a light venv links numpy and pyarrow)."""
    import os

    return sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(path, followlinks=True) for f in files)


def _import_seconds(python: Path, cwd: Path) -> float:
    code = "import time; t = time.perf_counter(); import anonymizer.release; print(time.perf_counter() - t)"
    return min(float(subprocess.run([str(python), "-c", code], cwd=cwd, check=True, capture_output=True, text=True).stdout) for _ in range(3))


def _timed(call) -> float:
    started = time.perf_counter()
    call()
    return round(time.perf_counter() - started, 3)


def reader_report(frames: int) -> dict:
    """The light reader's install size and import time, and one session's load per format."""
    import sysconfig
    import tomllib

    import torch
    from packaging.requirements import Requirement

    import anonymizer.release
    from anonymizer.body.registry import load_body_model
    from anonymizer.package.assemble import packaged_sessions
    from anonymizer.package.config import PackageConfig
    from anonymizer.package.mcap_shard import read_session_mcap
    from anonymizer.package.release import build_release
    from anonymizer.package.rig import SkeletonRig
    from anonymizer.package.signing import release_signing_key
    from anonymizer.package.stage import write_session
    from anonymizer.demo.sessions import synthetic_batches, synthetic_session

    sys.path.insert(0, str(REPO / "tests" / "unit"))  # the install tests' venv helpers, shared rather than copied
    from install_envs import build_wheel, copy_sources, make_venv, pip_install

    report: dict = {"frames": frames}
    with tempfile.TemporaryDirectory(prefix="reader-bench-") as tmp:
        root = Path(tmp)
        wheel = build_wheel(copy_sources(root / "src") / "reader", root / "wheels")
        python = make_venv(root / "venv", link=("numpy", "pyarrow"))
        pip_install(python, wheel)
        site = next((root / "venv" / "lib").glob("python*/site-packages"))
        report["light_install_mb"] = round(_du(site) / 1e6, 1)
        report["reader_wheel_kb"] = round(wheel.stat().st_size / 1e3, 1)
        meshes = tomllib.loads((REPO / "reader" / "pyproject.toml").read_text())["project"]["optional-dependencies"]["meshes"]
        pip_install(make_venv(root / "venv-meshes", link=("numpy", "pyarrow", *(Requirement(line).name for line in meshes))), wheel)
        report["meshes_install_mb"] = round(_du(next((root / "venv-meshes" / "lib").glob("python*/site-packages"))) / 1e6, 1)
        report["project_venv_mb"] = round(_du(Path(sysconfig.get_paths()["purelib"])) / 1e6, 1)
        report["import_s"] = {"light_venv": round(_import_seconds(python, root), 3), "project_venv": round(_import_seconds(Path(sys.executable), root), 3)}

        config = PackageConfig(dataset_name="bench", include_mesh_video=False)
        info = synthetic_session(frames)
        rig = SkeletonRig.from_anny(load_body_model("anny", dtype=torch.float64), info.phenotype, info.pose_bones)
        write_session(info, synthetic_batches(info), root / "work", config, rig)
        release_path = build_release(config, packaged_sessions(root / "work", {}), root / "release", build="bench", signing_key=release_signing_key(b"benchmark-secret-0123456789abcdef"))
        session = anonymizer.release.open(release_path).sessions[0]
        load = {
            "parquet": _timed(session.arrays),
            "npz": _timed(session.motion),
            "mcap": _timed(lambda: read_session_mcap(session.file("mcap"))),
        }
        for fmt in ("usd", "bvh", "gltf"):
            load[fmt] = _timed(lambda: _load(fmt, session.file(fmt)))
        report["load_one_session_s"] = load
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=135_000)
    parser.add_argument("--small", type=int, default=None, help="the shorter length (default: frames / 10)")
    parser.add_argument("--formats", default=",".join(FORMATS), help="comma-separated subset of " + ",".join(FORMATS))
    parser.add_argument("--child", nargs=3, metavar=("FORMAT", "FRAMES", "OUT"), help=argparse.SUPPRESS)
    parser.add_argument("--load", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--reader-frames", type=int, default=3000, help="frames of the session the reader loads")
    parser.add_argument("--reader-only", action="store_true", help="only the reader's install, import and loads")
    parser.add_argument("--mesh-frames", type=int, default=100, help="frames of the MCAP mesh figure (the demo's 4 s at 25 fps)")
    parser.add_argument("--mesh-only", action="store_true", help="only the MCAP mesh figure")
    args = parser.parse_args()
    if args.reader_only:
        print(json.dumps({"reader": reader_report(args.reader_frames)}))
        return
    if args.mesh_only:
        print(json.dumps({"mcap_mesh": mcap_mesh_report(args.mesh_frames)}))
        return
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
    report["mcap_mesh"] = mcap_mesh_report(args.mesh_frames)
    report["reader"] = reader_report(args.reader_frames)
    print(json.dumps(report))


if __name__ == "__main__":
    main()
