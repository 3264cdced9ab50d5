"""Paint-deposition model and coverage metric on real trimesh plates, against closed forms."""
from foldpath_ros.metrics import coverage as cov
import numpy as np
import pytest
import trimesh

MODEL = cov.SprayModel(max_face_edge=0.02)
R = MODEL.footprint_radius
SPEED = 0.3


def plate(half_x=0.3, half_y=0.3, cell=0.02, z=0.0, flip=False):
    """Return a flat grid plate at height ``z`` facing +z (or -z when ``flip``)."""
    xs = np.arange(-half_x, half_x + 1e-9, cell)
    ys = np.arange(-half_y, half_y + 1e-9, cell)
    grid_x, grid_y = np.meshgrid(xs, ys, indexing='ij')
    vertices = np.column_stack([grid_x.ravel(), grid_y.ravel(), np.full(grid_x.size, z)])
    index = np.arange(grid_x.size).reshape(grid_x.shape)
    a, b = index[:-1, :-1].ravel(), index[1:, :-1].ravel()
    c, d = index[1:, 1:].ravel(), index[:-1, 1:].ravel()
    faces = np.vstack([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    if flip:
        faces = faces[:, ::-1]
    return trimesh.Trimesh(vertices, faces, process=False)


def straight_pass(y, x_from=-0.5, x_to=0.5, speed=SPEED, spacing=0.004, z=0.0):
    """Return a constant-speed pass along x at lateral offset ``y``, spraying straight down."""
    count = int(round(abs(x_to - x_from) / spacing)) + 1
    positions = np.column_stack([np.linspace(x_from, x_to, count), np.full(count, y),
                                 np.full(count, z)])
    t = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))] / speed
    directions = np.tile([0.0, 0.0, -1.0], (count, 1))
    return t, positions, directions


def line_film(y, speed=SPEED):
    """
    Return the film (m) a long straight pass leaves at lateral offset ``y``, by hand.

    For beta = 2 the plane profile is q_max (1 - rho^2/R^2); across a pass,
    integral over x of (R^2 - y^2 - x^2) / R^2 dx = 4/3 (R^2 - y^2)^(3/2) / R^2.
    """
    assert MODEL.beta == 2.0
    chord = np.clip(R ** 2 - np.asarray(y) ** 2, 0.0, None)
    return MODEL.peak_rate / speed * 4.0 / 3.0 * chord ** 1.5 / R ** 2


def test_single_pass_matches_the_closed_form():
    mesh = cov.PaintMesh(plate(), MODEL.max_face_edge)
    film = cov.simulate_thickness(mesh, [straight_pass(0.0)], MODEL)
    # each face carries the film of its deposition cell, computed at the cell's largest face
    simulated_at = mesh.cell_centroids[mesh.face_cell]
    expected = line_film(simulated_at[:, 1])
    peak = line_film(0.0)
    assert np.max(np.abs(film - expected)) < 0.02 * peak
    assert film.max() == pytest.approx(peak, rel=0.03)
    assert np.all(film[np.abs(mesh.centroids[:, 1]) > R + 0.02] == 0)


def test_slower_pass_paints_thicker():
    mesh = cov.PaintMesh(plate(), MODEL.max_face_edge)
    fast = cov.simulate_thickness(mesh, [straight_pass(0.0, speed=0.4)], MODEL)
    slow = cov.simulate_thickness(mesh, [straight_pass(0.0, speed=0.2)], MODEL)
    assert np.allclose(slow, 2 * fast, rtol=1e-9, atol=0)
    assert fast.max() > 0


def test_film_falls_with_inverse_square_of_distance():
    mesh = cov.PaintMesh(plate(half_x=0.1, half_y=0.1, cell=0.005), 0.005)
    centre = np.argmin(np.linalg.norm(mesh.centroids[:, :2] - 0.0025, axis=1))
    hold = np.array([0.0, 1.0])
    near = (hold, np.array([[0.0025, 0.0025, 0.0]] * 2), np.array([[0, 0, -1.0]] * 2))
    # the same gun pose one stand-off farther up: deposition point 0.12 m above the plate
    far = (hold, np.array([[0.0025, 0.0025, 0.12]] * 2), np.array([[0, 0, -1.0]] * 2))
    near_film = cov.simulate_thickness(mesh, [near], MODEL)
    far_film = cov.simulate_thickness(mesh, [far], MODEL)
    assert near_film[centre] == pytest.approx(MODEL.peak_rate, rel=1e-3)
    assert far_film[centre] == pytest.approx(MODEL.peak_rate / 4, rel=1e-3)
    # the cone widens: the far footprint (radius 2 R = 0.15 m) covers the whole 0.2 m plate,
    # corners included, the near one (radius R) only a disc
    assert np.all(far_film > 0)
    assert np.max(np.linalg.norm(mesh.centroids[near_film > 0, :2], axis=1)) < R + 0.005


def test_faces_turned_away_get_no_paint():
    mesh = cov.PaintMesh(plate(flip=True), MODEL.max_face_edge)
    film = cov.simulate_thickness(mesh, [straight_pass(0.0)], MODEL)
    assert np.all(film == 0)


def test_occluded_faces_get_no_paint():
    blocker = trimesh.creation.box(extents=(0.1, 0.1, 0.01))
    blocker.apply_translation((0.0, 0.0, 0.06))
    scene = trimesh.util.concatenate([plate(), blocker])
    shadowed = cov.PaintMesh(scene, MODEL.max_face_edge)
    open_plate = cov.PaintMesh(plate(), MODEL.max_face_edge)
    passes = [straight_pass(0.0)]
    film = cov.simulate_thickness(shadowed, passes, MODEL)
    unshadowed = cov.simulate_thickness(open_plate, passes, MODEL)
    on_plate = np.abs(shadowed.centroids[:, 2]) < 1e-9
    under = on_plate & (np.abs(shadowed.centroids[:, 1]) < 0.01) & \
        (np.abs(shadowed.centroids[:, 0]) < 0.01)
    assert under.sum() >= 2
    assert np.all(film[under] == 0)
    # the same plate faces without the blocker are painted
    lookup = {tuple(np.round(c, 6)): i for i, c in enumerate(open_plate.centroids)}
    same = [lookup[tuple(np.round(c, 6))] for c in shadowed.centroids[under]]
    assert np.all(unshadowed[same] > 0.5 * line_film(0.0))
    # the blocker's top (inside the cone, which is 3.4 cm wide 5.5 cm below the nozzle) is
    # painted; without ray casting the shadow would be painted too
    top = (np.abs(shadowed.centroids[:, 2] - 0.065) < 1e-6) & \
        (np.abs(shadowed.centroids[:, 1]) < 0.02)
    assert top.sum() >= 2
    assert np.all(film[top] > 0)
    no_rays = cov.simulate_thickness(shadowed, passes, MODEL, occlusion=False)
    assert np.all(no_rays[under] > 0)


def raster(pass_count, spacing, keep=None, poses_per_pass=None, noise=0.0, seed=0):
    """Return passes at the centres of ``pass_count`` bands ``spacing`` wide across y = 0."""
    rng = np.random.default_rng(seed)
    offsets = (np.arange(pass_count) - (pass_count - 1) / 2) * spacing
    passes = []
    for k, y in enumerate(offsets):
        if keep is not None and not keep(k):
            continue
        t, positions, directions = straight_pass(y)
        if poses_per_pass is not None:  # as a network outputs it: few poses, a little noise
            index = np.linspace(0, len(t) - 1, poses_per_pass).round().astype(int)
            t, positions, directions = t[index], positions[index].copy(), directions[index]
            positions[:, :2] += rng.normal(scale=noise, size=(len(t), 2))
            t = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))] / SPEED
        passes.append((t, positions, directions))
    return passes


def test_raster_at_spray_width_spacing_as_a_network_outputs_it_is_covered():
    # 5 passes 0.15 m apart across a 0.75 m plate: footprints just touch. The "prediction" is
    # the same raster at 384 poses per pass with 2 mm of position noise, timed on its own.
    mesh = cov.PaintMesh(plate(half_y=0.375), MODEL.max_face_edge)
    reference = cov.simulate_thickness(mesh, raster(5, MODEL.spray_width), MODEL)
    predicted = cov.simulate_thickness(
        mesh, raster(5, MODEL.spray_width, poses_per_pass=384, noise=0.002), MODEL)
    result = cov.coverage(reference, predicted, mesh.areas)
    assert result.coverage_percent >= 99.0
    assert result.reference_area > 0.9 * 0.6 * 0.75 * 0.9


def test_removing_every_other_pass_drops_coverage_predictably():
    # Footprints that just touch (spacing = spray width) do not overlap, so each pass paints
    # its own band and nothing else: keeping passes 0, 2, 4 of 5 keeps exactly 3 of 5 equal
    # bands of the reference-painted area -> 60 %.
    mesh = cov.PaintMesh(plate(half_y=0.375), MODEL.max_face_edge)
    reference = cov.simulate_thickness(mesh, raster(5, MODEL.spray_width), MODEL)
    halved = cov.simulate_thickness(
        mesh, raster(5, MODEL.spray_width, keep=lambda k: k % 2 == 0), MODEL)
    result = cov.coverage(reference, halved, mesh.areas)
    assert result.coverage_percent == pytest.approx(60.0, abs=1.5)
    # and it agrees with the closed-form films put through the same definition
    offsets = (np.arange(5) - 2) * MODEL.spray_width
    y = mesh.centroids[:, 1]
    analytic_reference = sum(line_film(y - o) for o in offsets)
    analytic_halved = sum(line_film(y - o) for o in offsets[::2])
    expected = cov.coverage(analytic_reference, analytic_halved, mesh.areas)
    assert result.coverage_percent == pytest.approx(expected.coverage_percent, abs=1.5)


def test_coverage_definition_on_hand_made_films():
    areas = np.ones(11)
    reference = np.arange(11.0)  # one unpainted face, then 1..10
    # 10th percentile of the non-zero films (equal areas) is 1: all 10 painted faces count
    same = cov.coverage(reference, reference, areas)
    assert (same.threshold, same.coverage_percent, same.reference_area) == (1.0, 100.0, 10.0)
    half = cov.coverage(reference, reference / 2, areas)  # reaches 1 where reference >= 2
    assert half.coverage_percent == pytest.approx(90.0)
    flat = cov.coverage(reference, np.full(11, 5.0), areas)
    assert flat.coverage_percent == 100.0 and flat.uniformity_cv == 0.0
    none = cov.coverage(reference, np.zeros(11), areas)
    assert none.coverage_percent == 0.0 and np.isnan(none.uniformity_cv)
    # area weighting: a big face dominates the percentile
    weighted = cov.coverage(np.array([1.0, 2.0]), np.array([1.0, 0.0]), np.array([1.0, 19.0]))
    assert weighted.threshold == 2.0 and weighted.coverage_percent == 0.0


def test_stations_keep_the_spraying_time():
    t, positions, directions = straight_pass(0.0, spacing=0.001)
    spraying = positions[:, 0] < 0.0  # trigger off on the second half
    stations = cov.deposition_stations((t, positions, directions, spraying), MODEL)
    # 500 samples 1 mm apart spray: 499 full sample periods and two half ones
    assert stations[2].sum() == pytest.approx(499.5 * 0.001 / SPEED, rel=1e-9)
    assert np.all(stations[0][:, 0] < 0.0)
    gaps = np.linalg.norm(np.diff(stations[0], axis=0), axis=1)
    assert gaps.max() <= MODEL.step + 0.001 + 1e-9  # one bin plus one sample gap


def test_bad_inputs():
    with pytest.raises(ValueError, match='SprayModel.beta'):
        cov.SprayModel(beta=0.0)
    with pytest.raises(ValueError, match='max_range'):
        cov.SprayModel(max_range=0.1)
    with pytest.raises(ValueError, match='disagree'):
        cov.deposition_stations((np.zeros(3), np.zeros((4, 3)), np.zeros((4, 3))), MODEL)
    with pytest.raises(ValueError, match='non-decreasing'):
        cov.deposition_stations((np.array([0.0, 1.0, 0.5]), np.zeros((3, 3)),
                                 np.tile([0, 0, -1.0], (3, 1))), MODEL)
    with pytest.raises(ValueError, match='no face'):
        cov.coverage(np.zeros(3), np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match='differ'):
        cov.coverage(np.ones(3), np.ones(2), np.ones(3))
    with pytest.raises(ValueError, match='Trimesh'):
        cov.PaintMesh(np.zeros((3, 3)))
