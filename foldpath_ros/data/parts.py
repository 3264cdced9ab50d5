"""
Procedural PaintNet-like parts: cuboids, windows, shelves and containers, in metres, z up.

Every part is drawn from ``numpy.random.default_rng([category_index, seed])``, so a
``(category, seed)`` pair always gives the same geometry; the variety of the data set comes
from the geometry alone (the expert paths are a deterministic function of it, see
:mod:`foldpath_ros.data.expert`).

Besides the mesh, a :class:`Part` carries its :class:`Panel` list: the rectangular faces a
paint-shop programmer would raster, each with its own frame, in the order they are painted.

Conventions shared by all categories: the gun works from outside the part; the painting side
of windows and shelves (their front) faces -y; every part's lowest point is at z = 0.
Cuboids, shelves and containers stand on the floor there: their bottom face is not painted
and the gun never runs below it. Windows hang upright from a conveyor, so their bottom edge
is painted too and strokes may overshoot below it.

- ``cuboids``: one box, each side drawn in 0.2-1.5 m. Painted: top and the four walls
  (5 panels).
- ``windows``: a frame of stiles, rails, 0-4 mullions and 0-3 transoms (0.6-1.8 m wide,
  0.6-2.0 m tall, 5-10 cm deep), upright. Painted: the front face of every member
  (front: -y), the back face of every member, the four outer edges (8-26 panels). The
  reveals (the sides of the openings) are left to the overspray of the member strokes.
- ``shelves``: an open cabinet (0.4-1.2 m wide, 0.5-2.0 m tall, 0.25-0.5 m deep) with
  1-4 inner boards, open at the front (-y). Painted: outer top, left, right and back; in every
  compartment its ceiling, back wall, left and right walls and floor (13-29 panels). The
  2 cm front edges of the boards are left to the overspray.
- ``containers``: a large box (1.5-3.0 m long, 0.8-1.6 m wide, 0.8-1.8 m tall) whose walls
  are corrugated (smooth sine or rounded square wave, 1.5-4 cm amplitude) or, for the end
  walls, possibly flat. Painted: top and the four walls (5 panels).
"""
from dataclasses import dataclass
from dataclasses import field

import numpy as np

CATEGORIES = ('cuboids', 'windows', 'shelves', 'containers')


@dataclass(frozen=True)
class Corrugation:
    """
    A smooth periodic offset of a panel along its outward normal.

    ``offset(c) = amplitude * wave(2 pi c / period)`` where ``c`` is the panel coordinate
    named by ``axis`` (0: u, 1: v) in metres; ``wave`` is ``sin`` (``kind='sine'``) or a
    rounded square wave ``tanh(sharpness * sin) / tanh(sharpness)`` (``kind='square'``).
    The mesh is the piecewise-linear interpolation of ``samples`` (coordinates, offsets),
    and deposition points are placed on that interpolation, so they lie on the mesh exactly.
    """

    kind: str
    axis: int
    amplitude: float
    period: float
    sharpness: float = 3.0
    samples: tuple = field(default=(), repr=False)

    def wave(self, coordinate):
        """Return the analytic offset (metres) at panel coordinates ``coordinate`` (M,)."""
        phase = 2.0 * np.pi * np.asarray(coordinate, dtype=float) / self.period
        if self.kind == 'sine':
            return self.amplitude * np.sin(phase)
        return self.amplitude * np.tanh(self.sharpness * np.sin(phase)) / np.tanh(self.sharpness)

    def slope(self, coordinate):
        """Return the analytic derivative d offset / d coordinate (M,), dimensionless."""
        phase = 2.0 * np.pi * np.asarray(coordinate, dtype=float) / self.period
        dphase = 2.0 * np.pi / self.period
        if self.kind == 'sine':
            return self.amplitude * dphase * np.cos(phase)
        k = self.sharpness
        return (self.amplitude * k * dphase * np.cos(phase)
                / np.cosh(k * np.sin(phase)) ** 2 / np.tanh(k))

    def mesh_offset(self, coordinate):
        """Return the offset of the meshed (piecewise-linear) surface at ``coordinate`` (M,)."""
        coords, offsets = self.samples
        return np.interp(coordinate, coords, offsets)


@dataclass(frozen=True)
class Panel:
    """
    A rectangular face to be painted by one raster path.

    Points of the face are ``origin + a * u_axis + b * v_axis`` (+ a corrugation offset along
    ``normal``) for ``a in [0, length_u]``, ``b in [0, length_v]``, metres. Raster passes run
    along ``u_axis`` and step along ``v_axis``, the first pass starting at ``a = 0``.
    ``normal`` is the outward unit normal (the spray direction is ``-normal``).
    ``overshoot`` says, for the ``a = 0`` and ``a = length_u`` edges, whether the gun may run
    past the edge (free space) or must turn inside the face (a wall is in the way).
    """

    name: str
    origin: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    normal: np.ndarray
    length_u: float
    length_v: float
    overshoot: tuple = (True, True)
    corrugation: Corrugation = None


@dataclass(frozen=True)
class Part:
    """A procedural part: its mesh (trimesh.Trimesh, metres, z up) and its painted panels."""

    category: str
    seed: int
    mesh: object
    panels: tuple
    dimensions: dict

    @property
    def name(self):
        """Return the sample name used on disk, e.g. ``'cuboids_0000042'``."""
        return sample_name(self.category, self.seed)


def sample_name(category, seed):
    """Return the PaintNet sample folder name of a procedural part."""
    return f'{category}_{int(seed):07d}'


def make_part(category, seed):
    """Return the procedural :class:`Part` of ``category`` drawn from ``seed`` (int >= 0)."""
    if category not in CATEGORIES:
        raise ValueError(f'unknown category {category!r}; expected one of {CATEGORIES}')
    seed = int(seed)
    if seed < 0:
        raise ValueError(f'seed must be >= 0, got {seed}')
    rng = np.random.default_rng([CATEGORIES.index(category), seed])
    builder = _BUILDERS[category]
    mesh, panels, dimensions = builder(rng)
    return Part(category=category, seed=seed, mesh=mesh, panels=tuple(panels),
                dimensions=dimensions)


# --------------------------------------------------------------------------------------------
# Meshing helpers


def boxes_mesh(boxes):
    """
    Return the watertight boundary mesh of a union of axis-aligned boxes.

    ``boxes`` is a sequence of ``(lower (3,), upper (3,))`` corners in metres. Space is cut
    into the grid of every box bound; a grid cell is solid when its centre lies in a box, and
    a quad (two triangles, wound outward) is emitted wherever a solid cell meets empty space,
    so touching boxes leave no internal faces and no T-junctions.
    """
    import trimesh

    lowers = np.array([b[0] for b in boxes], dtype=float)  # (B, 3)
    uppers = np.array([b[1] for b in boxes], dtype=float)  # (B, 3)
    grid = [np.unique(np.round(np.concatenate([lowers[:, a], uppers[:, a]]), 9))
            for a in range(3)]
    centres = [(g[1:] + g[:-1]) / 2.0 for g in grid]
    inside = np.ones((len(boxes),) + tuple(len(c) for c in centres), dtype=bool)
    for a in range(3):
        shape = [1, 1, 1, 1]
        shape[a + 1] = len(centres[a])
        c = centres[a].reshape(shape)
        inside &= (c > lowers[:, a].reshape(-1, 1, 1, 1)) & (c < uppers[:, a].reshape(-1, 1, 1, 1))
    solid = inside.any(axis=0)  # (nx, ny, nz)

    vertices = []
    faces = []
    offset = 0
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        pad = [(0, 0)] * 3
        pad[a] = (1, 1)
        padded = np.pad(solid, pad)
        low = np.take(padded, np.arange(len(grid[a])), axis=a)  # cell before each grid plane
        high = np.take(padded, np.arange(1, len(grid[a]) + 1), axis=a)
        for sign, mask in ((1.0, low & ~high), (-1.0, high & ~low)):
            idx = np.argwhere(mask)  # (Q, 3) grid-plane index along a, cell indices along b, c
            if len(idx) == 0:
                continue
            q = len(idx)
            corners = np.empty((q, 4, 3))
            corners[:, :, a] = grid[a][idx[:, a]][:, None]
            bi, ci = idx[:, b], idx[:, c]
            b0, b1 = grid[b][bi], grid[b][bi + 1]
            c0, c1 = grid[c][ci], grid[c][ci + 1]
            corners[:, 0, b], corners[:, 0, c] = b0, c0
            corners[:, 1, b], corners[:, 1, c] = b1, c0
            corners[:, 2, b], corners[:, 2, c] = b1, c1
            corners[:, 3, b], corners[:, 3, c] = b0, c1
            # (b, c, a) is right-handed, so counter-clockwise in (b, c) faces +a.
            base = offset + 4 * np.arange(q)[:, None]
            if sign > 0:
                quad = np.array([[0, 1, 2], [0, 2, 3]])
            else:
                quad = np.array([[0, 2, 1], [0, 3, 2]])
            faces.append((base[:, None, :] + quad[None]).reshape(-1, 3))  # (2Q, 3)
            vertices.append(corners.reshape(-1, 3))  # (4Q, 3)
            offset += 4 * q
    return trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=True)


def _panel(name, origin, u_axis, v_axis, normal, length_u, length_v, overshoot=(True, True),
           corrugation=None):
    return Panel(name=name, origin=np.asarray(origin, dtype=float),
                 u_axis=np.asarray(u_axis, dtype=float), v_axis=np.asarray(v_axis, dtype=float),
                 normal=np.asarray(normal, dtype=float), length_u=float(length_u),
                 length_v=float(length_v), overshoot=tuple(overshoot), corrugation=corrugation)


_X = np.array([1.0, 0.0, 0.0])
_Y = np.array([0.0, 1.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])


def wall_panel(name, lower, upper, normal, overshoot=(True, True), corrugation_factory=None,
               on_floor=False):
    """
    Return the raster panel of a vertical face of the box ``[lower, upper]``.

    ``normal`` is one of +-x, +-y (outward). Seen from outside, passes run left to right
    starting at the top when the face is at least as wide as it is tall, otherwise top to
    bottom starting at the left. ``corrugation_factory(axis, length)`` may return a
    :class:`Corrugation` along the horizontal coordinate. ``on_floor``: the part stands on
    the floor at ``lower[2]``, so vertical passes turn above it instead of overshooting.
    """
    lower = np.asarray(lower, dtype=float)
    upper = np.asarray(upper, dtype=float)
    normal = np.asarray(normal, dtype=float)
    right = np.cross(_Z, normal)  # viewer's right, looking at the face along -normal
    axis = int(np.argmax(np.abs(normal)))
    plane = upper[axis] if normal[axis] > 0 else lower[axis]
    h_axis = int(np.argmax(np.abs(right)))
    width = upper[h_axis] - lower[h_axis]
    height = upper[2] - lower[2]
    top_left = np.empty(3)
    top_left[axis] = plane
    top_left[h_axis] = lower[h_axis] if right[h_axis] > 0 else upper[h_axis]
    top_left[2] = upper[2]
    if width >= height:
        corr = corrugation_factory(0, width) if corrugation_factory else None
        return _panel(name, top_left, right, -_Z, normal, width, height, overshoot, corr)
    corr = corrugation_factory(1, width) if corrugation_factory else None
    if on_floor:
        overshoot = (overshoot[0], False)
    return _panel(name, top_left, -_Z, right, normal, height, width, overshoot, corr)


def horizontal_panel(name, lower, upper, up, overshoot=(True, True)):
    """
    Return the raster panel of the top (``up=True``) or bottom face of ``[lower, upper]``.

    Passes run along the longer horizontal side, starting at the side nearest the gun
    (-y, or -x when passes run along y).
    """
    lower = np.asarray(lower, dtype=float)
    upper = np.asarray(upper, dtype=float)
    z = upper[2] if up else lower[2]
    normal = _Z if up else -_Z
    size = upper - lower
    origin = np.array([lower[0], lower[1], z])
    if size[0] >= size[1]:
        return _panel(name, origin, _X, _Y, normal, size[0], size[1], overshoot)
    return _panel(name, origin, _Y, _X, normal, size[1], size[0], overshoot)


# --------------------------------------------------------------------------------------------
# Categories


def _cuboid(rng):
    size = rng.uniform(0.2, 1.5, size=3)
    # Built in the canonical pose (foldpath_ros.data.canonical): the longer horizontal side
    # along x. A part at another yaw is turned into this pose before the network sees it.
    size[:2] = np.sort(size[:2])[::-1]
    lower = np.array([-size[0] / 2, -size[1] / 2, 0.0])
    upper = lower + size
    mesh = boxes_mesh([(lower, upper)])
    panels = [horizontal_panel('top', lower, upper, up=True)]
    for name, normal in (('front', -_Y), ('right', _X), ('back', _Y), ('left', -_X)):
        panels.append(wall_panel(name, lower, upper, normal, on_floor=True))
    return mesh, panels, {'size': size.tolist()}


def _window(rng):
    width = rng.uniform(0.6, 1.8)
    height = rng.uniform(0.6, 2.0)
    depth = rng.uniform(0.05, 0.10)
    stile = rng.uniform(0.05, 0.12)
    rail_top = rng.uniform(0.05, 0.12)
    rail_bottom = rng.uniform(0.06, 0.16)
    bar = rng.uniform(0.04, 0.08)
    max_mullions = int(np.clip((width - 2 * stile) // 0.3, 0, 4))
    max_transoms = int(np.clip((height - rail_top - rail_bottom) // 0.35, 0, 3))
    mullions = int(rng.integers(0, max_mullions + 1))
    transoms = int(rng.integers(0, max_transoms + 1))
    # Member centre lines: evenly spaced, jittered by up to 15 % of a light's size.
    x0 = -width / 2
    inner_w = width - 2 * stile
    lights_x = inner_w - mullions * bar
    xs = x0 + stile + (np.arange(1, mullions + 1) * (lights_x / (mullions + 1))
                       + (np.arange(mullions) + 0.5) * bar)
    xs = xs + rng.uniform(-0.15, 0.15, size=mullions) * lights_x / (mullions + 1)
    inner_h = height - rail_top - rail_bottom
    lights_z = inner_h - transoms * bar
    zs = rail_bottom + (np.arange(1, transoms + 1) * (lights_z / (transoms + 1))
                        + (np.arange(transoms) + 0.5) * bar)
    zs = zs + rng.uniform(-0.15, 0.15, size=transoms) * lights_z / (transoms + 1)
    # Vertical members (left stile, mullions, right stile) as x ranges, horizontal ones as z.
    verticals = ([(x0, x0 + stile)] + [(x - bar / 2, x + bar / 2) for x in xs]
                 + [(-x0 - stile, -x0)])
    horizontals = ([(height - rail_top, height)] + [(z - bar / 2, z + bar / 2) for z in zs[::-1]]
                   + [(0.0, rail_bottom)])
    boxes = [(np.array([a, 0.0, 0.0]), np.array([b, depth, height])) for a, b in verticals]
    boxes += [(np.array([x0, 0.0, a]), np.array([-x0, depth, b])) for a, b in horizontals]
    mesh = boxes_mesh(boxes)

    panels = []
    for side, normal, y in (('front', -_Y, 0.0), ('back', _Y, depth)):
        for i, (a, b) in enumerate(horizontals):
            lower, upper = np.array([x0, y, a]), np.array([-x0, y, b])
            panels.append(wall_panel(f'{side}_rail_{i}', lower, upper, normal))
        for i, (a, b) in enumerate(verticals):
            lower, upper = np.array([a, y, 0.0]), np.array([b, y, height])
            panels.append(wall_panel(f'{side}_stile_{i}', lower, upper, normal))
    lower, upper = np.array([x0, 0.0, 0.0]), np.array([-x0, depth, height])
    panels.append(horizontal_panel('edge_top', lower, upper, up=True))
    panels.append(wall_panel('edge_right', lower, upper, _X))
    panels.append(horizontal_panel('edge_bottom', lower, upper, up=False))
    panels.append(wall_panel('edge_left', lower, upper, -_X))
    dims = {'width': width, 'height': height, 'depth': depth, 'mullions': mullions,
            'transoms': transoms}
    return mesh, panels, dims


def _shelf(rng):
    width = rng.uniform(0.4, 1.2)
    height = rng.uniform(0.5, 2.0)
    depth = rng.uniform(0.25, 0.5)
    # Canonical pose: the width (x) clearly the longer horizontal side, outside the square
    # tie of foldpath_ros.data.canonical, so the open front always faces -y.
    width = max(width, depth / 0.9)
    board = rng.uniform(0.018, 0.025)
    back = rng.uniform(0.006, 0.012)
    x0 = -width / 2
    inner_h = height - 2 * board
    max_boards = int(np.clip(inner_h // 0.18 - 1, 1, 4))
    boards = int(rng.integers(1, max_boards + 1))
    # Compartment heights: a random partition of the free height, each >= 40 % of the mean.
    free = inner_h - boards * board
    weights = rng.uniform(0.4, 1.0, size=boards + 1)
    heights = free * weights / weights.sum()
    tops = height - board - np.concatenate([[0.0], np.cumsum(heights + board)[:-1]])
    compartments = [(top - h, top) for top, h in zip(tops, heights)]  # (z low, z high)

    boxes = [
        (np.array([x0, 0.0, 0.0]), np.array([x0 + board, depth, height])),
        (np.array([-x0 - board, 0.0, 0.0]), np.array([-x0, depth, height])),
        (np.array([x0, depth - back, 0.0]), np.array([-x0, depth, height])),
        (np.array([x0, 0.0, height - board]), np.array([-x0, depth, height])),
        (np.array([x0, 0.0, 0.0]), np.array([-x0, depth, board])),
    ]
    for low, _ in compartments[:-1]:
        boxes.append((np.array([x0, 0.0, low - board]), np.array([-x0, depth, low])))
    mesh = boxes_mesh(boxes)

    lower, upper = np.array([x0, 0.0, 0.0]), np.array([-x0, depth, height])
    panels = [horizontal_panel('outer_top', lower, upper, up=True),
              wall_panel('outer_left', lower, upper, -_X, on_floor=True),
              wall_panel('outer_right', lower, upper, _X, on_floor=True),
              wall_panel('outer_back', lower, upper, _Y, on_floor=True)]
    xl, xr, yb = x0 + board, -x0 - board, depth - back
    for k, (low, high) in enumerate(compartments):
        inner_w = xr - xl
        # Ceiling and floor: passes along x between the side walls, turning inside.
        panels.append(_panel(f'c{k}_ceiling', [xl, yb, high], _X, -_Y, -_Z, inner_w, yb,
                             overshoot=(False, False)))
        panels.append(wall_panel(f'c{k}_back', [xl, yb, low], [xr, yb, high], -_Y,
                                 overshoot=(False, False)))
        # Inner side walls: passes along the depth, from the open front (overshoot) to the back.
        panels.append(_panel(f'c{k}_left', [xl, 0.0, high], _Y, -_Z, _X, yb, high - low,
                             overshoot=(True, False)))
        panels.append(_panel(f'c{k}_right', [xr, 0.0, high], _Y, -_Z, -_X, yb, high - low,
                             overshoot=(True, False)))
        panels.append(_panel(f'c{k}_floor', [xl, 0.0, low], _X, _Y, _Z, inner_w, yb,
                             overshoot=(False, False)))
    dims = {'width': width, 'height': height, 'depth': depth, 'boards': boards}
    return mesh, panels, dims


def _corrugation(kind, axis, length, amplitude, period_hint, samples_per_period=8):
    periods = max(1, int(round(length / period_hint)))
    period = length / periods
    corr = Corrugation(kind=kind, axis=axis, amplitude=amplitude, period=period)
    coords = np.linspace(0.0, length, periods * samples_per_period + 1)
    offsets = corr.wave(coords)
    offsets[0] = offsets[-1] = 0.0
    return Corrugation(kind=kind, axis=axis, amplitude=amplitude, period=period,
                       samples=(coords, offsets))


def _container(rng):
    import trimesh

    length = rng.uniform(1.5, 3.0)
    width = rng.uniform(0.8, 1.6)
    height = rng.uniform(0.8, 1.8)
    kind = 'sine' if rng.random() < 0.5 else 'square'
    amplitude = rng.uniform(0.015, 0.04)
    period_hint = rng.uniform(0.12, 0.35)
    flat_ends = bool(rng.random() < 0.35)
    lower = np.array([-length / 2, -width / 2, 0.0])
    upper = -lower + np.array([0.0, 0.0, height])

    walls = []
    for name, normal in (('front', -_Y), ('right', _X), ('back', _Y), ('left', -_X)):
        corrugated = not (flat_ends and abs(normal[0]) > 0)

        def factory(axis, extent, corrugated=corrugated):
            if not corrugated:
                return None
            return _corrugation(kind, axis, extent, amplitude, period_hint)

        walls.append(wall_panel(name, lower, upper, normal, corrugation_factory=factory,
                                on_floor=True))

    # Footprint outline, counter-clockwise seen from above, walls in order front, right, back,
    # left; each wall contributes its horizontal samples (offset outward) except its last.
    outline = []
    for panel in walls:
        right = np.cross(_Z, panel.normal)
        corner = panel.origin - panel.origin[2] * _Z
        if panel.corrugation is None:
            coords, offsets = np.array([0.0]), np.array([0.0])
        else:
            coords, offsets = panel.corrugation.samples
            coords, offsets = coords[:-1], offsets[:-1]
        outline.append(corner + coords[:, None] * right + offsets[:, None] * panel.normal)
    outline = np.concatenate(outline)  # (M, 3) footprint vertices at z = 0
    m = len(outline)
    bottom = outline.copy()
    top = outline + height * _Z
    vertices = np.concatenate([bottom, top, [[0.0, 0.0, 0.0], [0.0, 0.0, height]]])
    i = np.arange(m)
    j = (i + 1) % m
    side = np.concatenate([np.stack([i, j, m + j], 1), np.stack([i, m + j, m + i], 1)])
    cap_bottom = np.stack([np.full(m, 2 * m), j, i], 1)
    cap_top = np.stack([np.full(m, 2 * m + 1), m + i, m + j], 1)
    mesh = trimesh.Trimesh(vertices, np.concatenate([side, cap_bottom, cap_top]), process=True)

    # The top's edges follow the corrugation: raster the rectangle inside the innermost wave.
    inset = np.array([amplitude if not flat_ends else 0.0, amplitude, 0.0])
    panels = [horizontal_panel('top', lower + inset, upper - inset, up=True)] + walls
    dims = {'length': length, 'width': width, 'height': height, 'kind': kind,
            'amplitude': amplitude, 'flat_ends': flat_ends}
    return mesh, panels, dims


_BUILDERS = {
    'cuboids': _cuboid,
    'windows': _window,
    'shelves': _shelf,
    'containers': _container,
}
