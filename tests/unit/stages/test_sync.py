import numpy as np
import pytest

from mmbev.core.geometry import transform_points, yaw_to_quat
from mmbev.core.sensors import CameraFrame, EgoPose, LidarSweep, load_rig
from mmbev.stages.sync.bundle import CameraBuffer, SweepBuffer, assemble_bundle, compensate_sweeps

RIG = load_rig()
LIDAR = RIG["LIDAR_TOP"]


def _pose(t_ns, x, y, yaw):
    return EgoPose(t_ns, np.array([x, y, 0.0]), yaw_to_quat(yaw))


def _sweep_seeing(point_global, pose, t_ns):
    """A sweep whose single point is a fixed global point, expressed in the LiDAR frame at `pose`."""
    to_lidar = LIDAR.ego_to_sensor @ pose.global_to_ego
    p = transform_points(to_lidar, np.array([point_global]))[0]
    return LidarSweep("LIDAR_TOP", t_ns, np.array([[*p, 10.0, 3.0]], dtype=np.float32), pose)


def test_compensation_maps_a_static_point_onto_itself():
    world_point = [20.0, 5.0, 1.0]
    s0 = _sweep_seeing(world_point, _pose(0, 0.0, 0.0, 0.0), 0)
    s1 = _sweep_seeing(world_point, _pose(50_000_000, 1.0, 0.2, 0.05), 50_000_000)
    s2 = _sweep_seeing(world_point, _pose(100_000_000, 2.0, 0.5, 0.12), 100_000_000)
    pts = compensate_sweeps([s0, s1, s2], LIDAR)
    assert pts.shape == (3, 5)
    assert np.allclose(pts[:, :3], pts[2, :3], atol=1e-4)
    assert np.allclose(pts[:, 4], [-0.1, -0.05, 0.0])
    assert np.allclose(pts[:, 3], 10.0)


def test_compensation_drops_each_sweeps_self_returns():
    """Returns within 1 m of the sensor (a real roof-mounted LiDAR's own vehicle: 23% of a nuScenes sweep) are no
    scene: every sweep loses them before compensation, the old sweeps' too."""
    near = np.array([[0.3, -0.2, -0.1, 13.0, 2.0], [0.0, 0.0, 0.0, 0.0, 0.0]], np.float32)
    far = np.array([[5.0, 1.0, -1.8, 11.0, 20.0]], np.float32)
    s0 = LidarSweep("LIDAR_TOP", 0, np.vstack([near, far]), _pose(0, 0.0, 0.0, 0.0))
    s1 = LidarSweep("LIDAR_TOP", 50_000_000, np.vstack([far, near]), _pose(50_000_000, 1.0, 0.0, 0.0))
    pts = compensate_sweeps([s0, s1], LIDAR)
    assert pts.shape == (2, 5)
    assert np.all(np.linalg.norm(pts[:, :3], axis=1) > 1.0)
    assert np.allclose(pts[:, 4], [-0.05, 0.0])


def test_sweep_buffer_refuses_out_of_order_and_keeps_capacity():
    buf = SweepBuffer(3)
    for t in (1, 2, 3, 4):
        assert buf.push(_sweep_seeing([1, 1, 1], _pose(t, 0, 0, 0), t))
    assert not buf.push(_sweep_seeing([1, 1, 1], _pose(2, 0, 0, 0), 2))
    assert len(buf) == 3 and [s.stamp_ns for s in buf.latest(10)] == [2, 3, 4]
    with pytest.raises(ValueError):
        SweepBuffer(0)


def test_bundle_takes_nearest_camera_in_slop_and_never_waits():
    sweeps, cams = SweepBuffer(), CameraBuffer()
    sweeps.push(_sweep_seeing([10, 0, 1], _pose(1_000_000_000, 0, 0, 0), 1_000_000_000))
    img = np.zeros((4, 4, 3), np.uint8)
    for t in (900_000_000, 990_000_000):
        cams.push(CameraFrame("CAM_FRONT", t, img, _pose(t, 0, 0, 0)))
    cams.push(CameraFrame("CAM_BACK", 800_000_000, img, _pose(0, 0, 0, 0)))  # too old
    b = assemble_bundle(7, sweeps, cams, LIDAR, 3, ["CAM_FRONT", "CAM_BACK", "CAM_FRONT_LEFT"], slop_s=0.05)
    assert b.frame_id == 7 and b.stamp_ns == 1_000_000_000 and b.sweeps == 1
    assert b.cameras["CAM_FRONT"].stamp_ns == 990_000_000
    assert set(b.missing_cameras) == {"CAM_BACK", "CAM_FRONT_LEFT"}


def test_range_split_bundle_keeps_the_near_field_of_the_newest_sweeps_and_the_far_field_of_all():
    """planner.far_range_m: a plan with sweeps=2, far_sweeps=4 bundles every point of the newest two sweeps and only
    the points beyond far_range_m of the two before them (the near field holds most points; far objects get the
    denser cloud)."""
    buf = SweepBuffer()
    for k in range(5):
        t = k * 50_000_000
        pose = _pose(t, 0.0, 0.0, 0.0)
        near = _sweep_seeing([5.0, 0.0, 1.0], pose, t).points
        far = _sweep_seeing([30.0, 0.0, 1.0], pose, t).points
        buf.push(LidarSweep("LIDAR_TOP", t, np.vstack([near, far]), pose))
    b = assemble_bundle(0, buf, CameraBuffer(), LIDAR, 2, [], 0.05, far_sweeps=4, far_range_m=20.0)
    assert b.sweeps == 2 and b.far_sweeps == 4
    rows = sorted((float(np.hypot(*p[:2])) > 20.0, int(round(-p[4] / 0.05))) for p in b.points)  # (far?, age)
    assert rows == [(False, 0), (False, 1), (True, 0), (True, 1), (True, 2), (True, 3)]
    plain = assemble_bundle(0, buf, CameraBuffer(), LIDAR, 2, [], 0.05)
    assert plain.sweeps == 2 and len(plain.points) == 4  # no far split: the newest two sweeps, both points each


def test_the_sync_baseline_waits_for_the_cameras_of_a_bundles_window_but_not_forever():
    """A bundle's window is complete once each camera has sent a frame past it (each camera's frames come in
    order); until then the sync baseline's intake waits, at most its timeout (a camera that stopped)."""
    import threading
    import time as _time
    from mmbev.stages.sync.step import CameraIntake

    class Feed:
        def __init__(self, frames):
            self.frames = list(frames)

        def poll(self):
            return self.frames.pop(0) if self.frames else None

    img = np.zeros((2, 2, 3), np.uint8)
    frame = lambda ch, t: CameraFrame(ch, t, img, _pose(t, 0, 0, 0))  # noqa: E731
    front, back = Feed([frame("CAM_FRONT", 100), frame("CAM_FRONT", 300)]), Feed([frame("CAM_BACK", 90)])
    intake = CameraIntake({"CAM_FRONT": front, "CAM_BACK": back}, keep=4)
    late = threading.Timer(0.05, lambda: back.frames.append(frame("CAM_BACK", 250)))  # published after a while
    late.start()
    assert intake.await_window(["CAM_FRONT", "CAM_BACK"], 200, timeout_s=5.0)
    late.join()
    assert intake.buffer.nearest("CAM_BACK", 200, 200).stamp_ns == 90  # the window's frames are in, not the later
    assert intake.buffer.nearest("CAM_FRONT", 200, 200).stamp_ns == 100
    t0 = _time.monotonic()
    stopped = CameraIntake({"CAM_FRONT": Feed([frame("CAM_FRONT", 100)])}, keep=4)
    assert not stopped.await_window(["CAM_FRONT"], 200, timeout_s=0.2)
    assert _time.monotonic() - t0 >= 0.2
