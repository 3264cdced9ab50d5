"""
Issue 12's acceptance, live: an unseen box, turned, published to the running node (real DDS).

The node runs its default model, the shipped model set (its selector must hand the box to the
cuboids model), with its default parameters (confidence threshold 0.5, surface snap, low-pass,
duplicate tests). A 1.0 x 0.6 x 0.5 m box no training part has,
standing on the floor and turned by 145 degrees about the vertical, is sampled (20,000
points) and published as a PointCloud2; the plan must paint each of its five faces with one
path, and the published deposition points must lie within 1 cm of the surface at the median.
"""
import importlib.util
import math
from pathlib import Path

from foldpath_ros.data.canonical import rotation_z
from foldpath_ros.data.surface import sample_surface
from foldpath_ros.planner import SHIPPED_MODEL_SET
from foldpath_ros.ros.cloud import encode_cloud
import numpy as np
import pytest
from ros_harness import next_stamp, PlannerClient, PlannerProcess

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]


def _unseen_parts():
    spec = importlib.util.spec_from_file_location('unseen_parts',
                                                  REPO / 'scripts' / 'unseen_parts.py')
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _nozzle_axis(quaternion):
    """Return the tool frame's +z (the node's default nozzle_axis) for ``(x, y, z, w)``."""
    x, y, z, w = quaternion
    return np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


def test_unseen_box_at_145_degrees_gets_one_path_per_face_on_its_surface():
    """Five paths, one per painted face, median deposition point < 1 cm off the surface."""
    import trimesh

    unseen = _unseen_parts()
    mesh = unseen.box_mesh((1.0, 0.6, 0.5))
    rotation = rotation_z(math.radians(145.0))
    points = sample_surface(mesh.vertices, mesh.faces, 20000, np.random.default_rng(0))
    turned = mesh.copy()
    transform = np.eye(4)
    transform[:3, :3] = rotation
    turned.apply_transform(transform)
    process = PlannerProcess(REPO / 'models' / SHIPPED_MODEL_SET,
                             {'cloud_reliability': 'reliable'})
    client = PlannerClient(process)
    try:
        client.wait_ready()
        client.wait_subscribed()
        stamp = next_stamp()
        client.publish(encode_cloud(points @ rotation.T, frame_id='cell', stamp=stamp))
        plan = client.plan_for(stamp, timeout=90.0)
    finally:
        client.close()
        code = process.interrupt()
    assert code == 0, process.output()[-2000:]
    assert 'model cuboids (selector: cuboids at' in process.output(), process.output()[-2000:]
    assert len(plan['paths']) == 5, plan['confidences']
    assert min(plan['confidences']) >= 0.5
    faces = []
    deposits = []
    for path in plan['paths']:
        poses = path.poses
        assert path.header.frame_id == 'cell' and len(poses) > 10
        positions = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z]
                              for p in poses])
        axes = np.array([_nozzle_axis((p.pose.orientation.x, p.pose.orientation.y,
                                       p.pose.orientation.z, p.pose.orientation.w))
                         for p in poses])
        faces.append(unseen.faces_painted([np.concatenate([positions, axes], axis=1)],
                                          rotation))
        deposits.append(positions)
    painted = {face: sum(count[face] for count in faces) for face in unseen.FACES}
    assert painted == dict.fromkeys(unseen.FACES, 1), painted
    _, distance, _ = trimesh.proximity.closest_point(turned, np.concatenate(deposits)[::5])
    assert np.median(distance) < 0.01, np.median(distance)
