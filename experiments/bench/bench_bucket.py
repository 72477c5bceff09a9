"""Bucket-volume estimate timings (printed, not asserted), against Open3D's point-to-plane ICP as a reference.

Two scans, synthetic as in tests/test_bucket_volume.py (the CAD mesh and a known load ray cast from the
bucket camera's two holds, stereo noise):
- `extwin bucket` on a 200k-point PLY (the two holds at 1280x720, plus ground and a wall around the bucket):
  the whole command, reading included (target <= 1 s), and the estimate alone;
- the pipeline's per-dig estimate on a typical merged two-hold scan (640x360 per hold, ~31k points; target
  <= 0.5 s).
The reference is what the obvious implementation would do for the registration alone: Open3D's
registration_icp, point-to-plane, the same shrinking correspondence distances, on the scan averaged in 3 mm
voxels against 40 000 points sampled on the mesh. Wall and CPU seconds are both printed: on a shared machine
the wall time also counts the waits for a core.

With a recording (a twin run's recording.mcap), also the pipeline's two bucket stages on it, per dig: merging the
bucket-camera frames that the captures stage read (bucket_scans) and the estimates (bucket_volumes). The twin's bucket
camera gives ~100k points per dig (two holds of three frames), more than the synthetic scan above.

    python experiments/bench/bench_bucket.py [REPEATS] [RECORDING]
"""
from __future__ import annotations

import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))  # the synthetic scans of the tests

from perception.bucket import Bucket  # noqa: E402
from perception.bucket_volume import estimate_bucket_volume  # noqa: E402
from pipeline.cli import main as extwin  # noqa: E402
from test_bucket_volume import background, pose_error, two_hold_scan  # noqa: E402
from test_volume_cli import write  # noqa: E402

VOLUME_M3 = 0.02


def timed(fn, repeats: int) -> tuple[float, float, object]:
    """Best wall and CPU seconds of `repeats` calls, and the last result."""
    wall, cpu, out = [], [], None
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return min(wall), min(cpu), out


def reference_icp(bucket, pts: np.ndarray, noise_m: float = 0.003, max_offset_m: float = 0.05) -> np.ndarray:
    """Open3D point-to-plane ICP of the scan (in the bucket's guessed frame) onto points sampled on the mesh:
    bucket -> scan (4x4)."""
    import open3d as o3d
    import trimesh
    reg = o3d.pipelines.registration
    mp, fi = trimesh.sample.sample_surface(bucket.mesh, 40_000, seed=0)
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(mp, float)))
    target.normals = o3d.utility.Vector3dVector(np.asarray(bucket.mesh.face_normals[fi], float))
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(0.003)
    T = np.eye(4)
    floor = max(2.5 * noise_m, 0.005)
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-8, relative_rmse=1e-8, max_iteration=12)
    for dist in sorted({max(x, floor) for x in (max_offset_m, 0.6 * max_offset_m, 0.35 * max_offset_m,
                                                 0.2 * max_offset_m, 1.6 * floor, floor)}, reverse=True):
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist / 2.0))
        T = np.asarray(reg.registration_icp(src, target, dist, T, est, crit).transformation)
    return np.linalg.inv(T)


def pipeline_stages(recording: Path, repeats: int) -> None:
    """Per-dig wall and CPU seconds of the bucket stages on a recording (best of `repeats`, after a warm-up)."""
    from pipeline.bucket import bucket_scans, bucket_volumes
    from pipeline.reading import captures
    from pipeline.state import MonitorConfig, RunState
    st = RunState(recording, None, MonitorConfig(), None)
    w_c, c_c, st.captures = timed(lambda: captures(st), 1)  # the one pass that reads the bucket frames too
    st.bucket_scans = bucket_scans(st)  # imports, the mesh's scene and cavity grid: once per process
    if not st.bucket_scans:
        print(f"{recording}: no bucket-camera frames")
        return
    bucket_volumes(st)
    n = len(st.bucket_scans)
    w_s, c_s, scans = timed(lambda: bucket_scans(st), repeats)
    st.bucket_scans = scans
    w_v, c_v, vols = timed(lambda: bucket_volumes(st), repeats)
    pts = [len(s.points) for s in scans.values()]
    ok = sum(d.volume_m3 is not None for d in vols.digs.values())
    print(f"pipeline bucket stages on {recording} ({n} digs, {min(pts)}-{max(pts)} points each, {ok} volumes; "
          f"the captures stage, whose pass over the file reads the bucket camera's frames, {w_c:.2f} s wall):")
    print(f"  bucket_scans {w_s / n:.3f} s wall, {c_s / n:.3f} s CPU per dig; bucket_volumes {w_v / n:.3f} s wall, "
          f"{c_v / n:.3f} s CPU per dig; both {(w_s + w_v) / n:.3f} s wall, {(c_s + c_v) / n:.3f} s CPU   "
          f"(target <= 0.5 s)")


def main() -> int:
    repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 3
    if len(sys.argv) > 2:
        pipeline_stages(Path(sys.argv[2]), repeats)
    bucket = Bucket.load()
    rng = np.random.default_rng(0)

    typical, T_typ = two_hold_scan(bucket, VOLUME_M3, rng)
    estimate_bucket_volume(typical, bucket)  # the mesh's scene and cavity grid, once per process
    w_dig, c_dig, r = timed(lambda: estimate_bucket_volume(typical, bucket), repeats)
    ang, dt = pose_error(bucket, r.transform, T_typ)
    w_ref, c_ref, T_ref = timed(lambda: reference_icp(bucket, typical), repeats)
    ang_ref, dt_ref = pose_error(bucket, T_ref, T_typ)
    print(f"per-dig estimate, merged two-hold scan of {len(typical)} points ({VOLUME_M3} m3 loaded):")
    print(f"  estimate_bucket_volume: {w_dig:.3f} s wall, {c_dig:.3f} s CPU   (target <= 0.5 s)  "
          f"volume {r.volume_m3:.5f} m3, pose {ang:.3f} deg / {dt * 1000:.2f} mm")
    print(f"  reference (Open3D ICP, registration only): {w_ref:.3f} s wall, {c_ref:.3f} s CPU  "
          f"pose {ang_ref:.3f} deg / {dt_ref * 1000:.2f} mm   -> estimate/reference {w_dig / w_ref:.2f}x wall")

    hd, T_hd = two_hold_scan(bucket, VOLUME_M3, rng, w=1280, h=720, f=700.0)
    bg = background(rng, T_hd, n=max(int((200_000 - len(hd)) / 1.75), 0))
    big = np.vstack([hd, bg])[:200_000]
    with tempfile.TemporaryDirectory() as d:
        f = write(Path(d) / "scan.ply", big)
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            w_cli, c_cli, code = timed(lambda: extwin(["bucket", str(f), "--json"]), repeats)
        out = json.loads(buf.getvalue().strip().splitlines()[-1])
    w_est, c_est, r = timed(lambda: estimate_bucket_volume(big, bucket), repeats)
    ang, dt = pose_error(bucket, r.transform, T_hd)
    lo, hi = bucket.mesh.bounds
    box = np.all((big >= lo - [0.07, 0.07, 0.32]) & (big <= hi + 0.07), axis=1)  # the estimator's crop, given
    w_ref, c_ref, T_ref = timed(lambda: reference_icp(bucket, big[box]), repeats)
    ang_ref, dt_ref = pose_error(bucket, T_ref, T_hd)
    print(f"extwin bucket on a {len(big)}-point PLY ({len(hd)} on the bucket and its load):")
    print(f"  the command (read + estimate + JSON): {w_cli:.3f} s wall, {c_cli:.3f} s CPU   (target <= 1 s)  "
          f"exit {code}, volume {out['volume_m3']:.5f} m3")
    print(f"  the estimate alone: {w_est:.3f} s wall, {c_est:.3f} s CPU   pose {ang:.3f} deg / {dt * 1000:.2f} mm")
    print(f"  reference (Open3D ICP, registration only): {w_ref:.3f} s wall, {c_ref:.3f} s CPU  "
          f"pose {ang_ref:.3f} deg / {dt_ref * 1000:.2f} mm   -> estimate/reference {w_est / w_ref:.2f}x wall")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
