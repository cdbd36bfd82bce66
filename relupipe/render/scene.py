"""PNG pictures of a labelled mesh and of its polycube: scenes as plain arrays, three renderers.

``render_labels.png``: three views side by side of the labelled mesh (the cut mesh when there
is one), faces in the label colours of ``relupipe.render.colors``, boundaries as black lines, pins as
small dark spheres. ``render_polycube.png``: the same three views of the polycube with its
chart boundaries.

Backends (``backend``; 'auto' takes the first that works, in this order):

``raycast``
    open3d's ``RaycastingScene`` (Embree, CPU): one ray per pixel, each pixel the exact
    colour of the face it hits (flat, unlit); boundary lines are sampled densely, projected
    and depth-tested against the ray-cast depth. Deterministic, needs no graphics stack.
``open3d``
    open3d's offscreen renderer (Filament; here on Mesa's CPU Vulkan driver, llvmpipe) with
    the unlit shader and post-processing off, so label colours are exact too, with
    antialiased lines. Filament can abort the process when it cannot start, and on llvmpipe
    under load ``render_to_image`` has been seen to hang for good (also when one renderer
    draws a second scene), so every scene renders in a fresh child process with a
    time-out; a failure is remembered for the rest of the process.
``matplotlib``
    ``mpl_toolkits.mplot3d``, painter's algorithm: slower, approximate occlusion of lines.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

#: View directions (from the centre towards the camera) of the three panels.
VIEW_DIRECTIONS = np.array([[1.0, -1.3, 0.9], [-1.0, 1.3, 0.9], [0.35, 0.5, -1.0]])
BACKGROUND = (1.0, 1.0, 1.0)
LINE_COLOR = (0.0, 0.0, 0.0)
PIN_COLOR = (0.15, 0.15, 0.15)
#: Colour of open (mesh border) edges, and the darkest a shaded face gets (fraction of its colour).
OPEN_COLOR = (0.85, 0.0, 0.0)
SHADE_AMBIENT = 0.5

_OPEN3D_FAILED: str | None = None  # reason the offscreen renderer failed in this process


# ----------------------------------------------------------------------------------------------
# scene description (plain arrays, so it can be handed to a child process)
# ----------------------------------------------------------------------------------------------
def label_edges(mesh, labels: np.ndarray) -> np.ndarray:
    """(K, 2, 3) segments of the mesh edges whose two faces carry different labels."""
    ef = mesh.edge_faces
    inner = ef[:, 1] >= 0
    diff = np.zeros(len(ef), dtype=bool)
    diff[inner] = labels[ef[inner, 0]] != labels[ef[inner, 1]]
    e = mesh.edges[diff]
    return mesh.vertices[e]


def polylines_to_segments(polylines) -> np.ndarray:
    """(K, 2, 3) segments of a list of (n_i, 3) polylines."""
    segs = [np.stack([p[:-1], p[1:]], axis=1) for p in (np.asarray(q, float) for q in polylines) if len(p) > 1]
    return np.concatenate(segs) if segs else np.zeros((0, 2, 3))


def boundary_polylines(boundaries) -> list[np.ndarray] | None:
    """The polylines (n_i, 3) of ``state.boundaries``, whatever container holds them."""
    if boundaries is None:
        return None
    for key in ("polylines", "curves", "lines"):
        obj = getattr(boundaries, key, None)
        if obj is None and isinstance(boundaries, dict):
            obj = boundaries.get(key)
        if obj is not None:
            return _as_point_lists(obj)
    if isinstance(boundaries, (list, tuple)):
        return _as_point_lists(boundaries)
    return None


def _as_point_lists(items) -> list[np.ndarray] | None:
    out = []
    for item in items:
        if isinstance(item, dict):
            item = item.get("points", item.get("vertices"))
        else:
            item = getattr(item, "points", item)
        try:
            arr = np.asarray(item, dtype=np.float64)
        except (TypeError, ValueError):
            return None
        if arr.ndim != 2 or arr.shape[1] != 3:
            return None
        out.append(arr)
    return out


def scene_arrays(vertices, faces, labels, segments=None, pins=None) -> dict[str, np.ndarray]:
    """Arrays describing one picture: mesh, per-face labels, line segments, pin points."""
    return {
        "vertices": np.asarray(vertices, dtype=np.float64),
        "faces": np.asarray(faces, dtype=np.int64),
        "labels": np.asarray(labels, dtype=np.int64),
        "segments": np.zeros((0, 2, 3)) if segments is None else np.asarray(segments, dtype=np.float64).reshape(-1, 2, 3),
        "pins": np.zeros((0, 3)) if pins is None else np.asarray(pins, dtype=np.float64).reshape(-1, 3),
    }


def face_colors(scene: dict) -> np.ndarray:
    """(F, 3) RGB in [0, 1] of the scene's faces: its ``face_colors`` when given, else the label colours."""
    from relupipe.render.colors import label_colors

    given = scene.get("face_colors")
    if given is not None and len(given) == len(scene["faces"]):
        return np.asarray(given, dtype=np.float64)
    return label_colors(scene["labels"])


def hex_scene(V, H, shade: bool = True) -> dict:
    """The boundary quads of hex mesh ``(V, H)`` (two triangles each) coloured by their hex's
    scaled Jacobian (``relupipe.render.colors.quality_colors``), with the quad edges as thin lines
    (``line_scale``); ``scaled_jacobian`` holds the per-hex values (for the colour bar)."""
    from relupipe.render.colors import quality_colors
    from relupipe.volume.hexmesh import hex_boundary_quads, scaled_jacobian

    V = np.asarray(V, dtype=np.float64)
    H = np.asarray(H, dtype=np.int64)
    Q, owner = hex_boundary_quads(H, owners=True)
    sj = scaled_jacobian(V, H)
    tris = np.concatenate([Q[:, [0, 1, 2]], Q[:, [0, 2, 3]]])
    edges = np.sort(np.stack([Q, np.roll(Q, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    edges = np.unique(edges, axis=0)
    sc = scene_arrays(V, tris, np.full(len(tris), -1), V[edges])
    sc["face_colors"] = np.tile(quality_colors(sj[owner]), (2, 1))
    sc["scaled_jacobian"] = sj
    sc["line_scale"] = np.array(1.0 / 3.0)  # the grid thinner than chart boundaries
    return decorate_scene(sc, shade)


def decorate_scene(scene: dict, shade: bool = True, invalid=None, open_segments=None) -> dict:
    """``scene`` with the ray caster's optional keys: Lambert ``shade``, per-face ``invalid``
    (hatched) and ``open_segments`` (drawn red); other backends ignore them."""
    out = dict(scene, shade=np.array(bool(shade)))
    if invalid is not None:
        out["invalid"] = np.asarray(invalid, dtype=bool)
    if open_segments is not None:
        out["open_segments"] = np.asarray(open_segments, dtype=np.float64).reshape(-1, 2, 3)
    return out


def view_bases(V: np.ndarray, fov: float = 30.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """(right, up) screen directions of the three panels (for an axis triad)."""
    out = []
    for direction in VIEW_DIRECTIONS:
        center, eye, up, _ = _camera(V, direction, fov)
        f = (center - eye) / np.linalg.norm(center - eye)
        r = np.cross(f, up)
        r /= np.linalg.norm(r)
        out.append((r, np.cross(r, f)))
    return out


def lift_segments(V: np.ndarray, F: np.ndarray, segments: np.ndarray, offset: float) -> np.ndarray:
    """Segments moved ``offset`` along the normal of the nearest vertex, so they are drawn
    above the surface they lie on instead of fighting with it for depth."""
    from scipy.spatial import cKDTree

    from relupipe.mesh import Mesh

    if len(segments) == 0:
        return segments
    normals = Mesh(V, F).vertex_normals
    pts = segments.reshape(-1, 3)
    _, idx = cKDTree(V).query(pts)
    return (pts + offset * normals[idx]).reshape(segments.shape)


def front_segments(V: np.ndarray, F: np.ndarray, segments: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Segments with a face facing ``direction`` among the faces nearest their midpoint
    (matplotlib has no depth test for lines, so the back ones would show through)."""
    from scipy.spatial import cKDTree

    from relupipe.mesh import Mesh

    if len(segments) == 0:
        return segments
    normals = Mesh(V, F).face_normals
    k = min(6, len(F))
    _, idx = cKDTree(V[F].mean(axis=1)).query(segments.mean(axis=1), k=k)
    idx = np.asarray(idx).reshape(len(segments), k)
    return segments[(normals[idx] @ direction > 1e-6).any(axis=1)]


def _camera(V: np.ndarray, direction: np.ndarray, fov_deg: float):
    lo, hi = V.min(0), V.max(0)
    center = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(V - center, axis=1).max()) if len(V) else 1.0  # bounding sphere
    radius = radius or 1.0
    d = direction / np.linalg.norm(direction)
    dist = 1.15 * radius / np.sin(np.radians(fov_deg) / 2)
    up = np.array([0.0, 0.0, 1.0])
    if abs(d @ up) > 0.95:
        up = np.array([0.0, 1.0, 0.0])
    return center, center + d * dist, up, radius


# ----------------------------------------------------------------------------------------------
# open3d (Filament) renderer: runs in a child process
# ----------------------------------------------------------------------------------------------
def _render_open3d_inprocess(scenes: list[dict], width: int, height: int, line_width: float,
                             pin_radius: float, fov: float = 30.0) -> list[np.ndarray]:
    """One (H, 3W, 3) uint8 image per scene (three views side by side). Call in a child."""
    import open3d as o3d
    from open3d.visualization import rendering

    r = rendering.OffscreenRenderer(width, height)
    r.scene.set_background([*BACKGROUND, 1.0])
    r.scene.view.set_post_processing(False)
    unlit = rendering.MaterialRecord()
    unlit.shader = "defaultUnlit"
    line_mat = rendering.MaterialRecord()
    line_mat.shader = "unlitLine"
    line_mat.line_width = float(line_width)
    out = []
    for i, sc in enumerate(scenes):
        V, F, segs, pins = sc["vertices"], sc["faces"], sc["segments"], sc["pins"]
        _, _, _, radius = _camera(V, VIEW_DIRECTIONS[0], fov)
        # one triangle soup (per-face colours need vertices per face) holding the pins too:
        # Filament on llvmpipe has hung when several unlit geometries shared the scene
        pts = [V[F].reshape(-1, 3)]
        cols = [np.repeat(face_colors(sc), 3, axis=0)]
        if len(pins):
            ball = o3d.geometry.TriangleMesh.create_sphere(radius=pin_radius * radius, resolution=10)
            bv, bf = np.asarray(ball.vertices), np.asarray(ball.triangles)
            soup = (bv[bf].reshape(1, -1, 3) + pins[:, None, :]).reshape(-1, 3)
            pts.append(soup)
            cols.append(np.tile(PIN_COLOR, (len(soup), 1)))
        pts = np.concatenate(pts)
        tri = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(pts),
            o3d.utility.Vector3iVector(np.arange(len(pts), dtype=np.int32).reshape(-1, 3)))
        tri.vertex_colors = o3d.utility.Vector3dVector(np.concatenate(cols))
        if i:
            r.scene.clear_geometry()
        r.scene.add_geometry("mesh", tri, unlit)
        if len(segs):
            lp = lift_segments(V, F, segs, 3e-3 * radius).reshape(-1, 3)
            ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(lp),
                                      o3d.utility.Vector2iVector(np.arange(len(lp), dtype=np.int32).reshape(-1, 2)))
            ls.paint_uniform_color(LINE_COLOR)
            r.scene.add_geometry("lines", ls, line_mat)
        panels = []
        for direction in VIEW_DIRECTIONS:
            center, eye, up, _ = _camera(V, direction, fov)
            r.setup_camera(fov, center, eye, up)
            panels.append(np.asarray(r.render_to_image())[..., :3].copy())
        out.append(np.concatenate(panels, axis=1))
    return out


def _worker(npz_path: str, out_prefix: str) -> None:
    """Child-process entry: render the scenes of ``npz_path`` into ``out_prefix<i>.npy``."""
    data = np.load(npz_path, allow_pickle=False)
    n = int(data["n_scenes"])
    scenes = [{k: data[f"{i}_{k}"] for k in ("vertices", "faces", "labels", "segments", "pins", "face_colors")
               if f"{i}_{k}" in data} for i in range(n)]
    imgs = _render_open3d_inprocess(scenes, int(data["width"]), int(data["height"]),
                                    float(data["line_width"]), float(data["pin_radius"]))
    for i, img in enumerate(imgs):
        np.save(f"{out_prefix}{i}.npy", img)


def render_open3d(scenes: list[dict], width: int = 600, height: int = 600, line_width: float = 2.0,
                  pin_radius: float = 0.02, timeout: float = 120.0) -> list[np.ndarray]:
    """Render ``scenes`` with open3d's offscreen renderer, one child process per scene.

    (Filament on llvmpipe has hung when one renderer drew a second scene after
    ``clear_geometry``, so each scene gets a fresh process.) Raises ``RuntimeError`` with the
    child's last words when the renderer cannot start or hangs; the failure is remembered, so
    later calls in this process fail at once.
    """
    return [_render_open3d_child(sc, width, height, line_width, pin_radius, timeout) for sc in scenes]


def _render_open3d_child(scene: dict, width, height, line_width, pin_radius, timeout) -> np.ndarray:
    global _OPEN3D_FAILED
    if _OPEN3D_FAILED is not None:
        raise RuntimeError(_OPEN3D_FAILED)
    with tempfile.TemporaryDirectory(prefix="relupipe-render-") as tmp:
        arrays = {"n_scenes": 1, "width": width, "height": height,
                  "line_width": line_width, "pin_radius": pin_radius}
        arrays.update({f"0_{k}": v for k, v in scene.items()})
        npz = os.path.join(tmp, "scene.npz")
        np.savez(npz, **arrays)
        prefix = os.path.join(tmp, "img")
        code = f"from relupipe.render.scene import _worker; _worker({npz!r}, {prefix!r})"
        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        try:
            proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                  timeout=timeout, env=env)
        except subprocess.TimeoutExpired:
            _OPEN3D_FAILED = f"open3d offscreen renderer did not finish in {timeout:.0f} s"
            raise RuntimeError(_OPEN3D_FAILED) from None
        out = f"{prefix}0.npy"
        if proc.returncode != 0 or not os.path.exists(out):
            tail = (proc.stderr or proc.stdout or "").strip().splitlines()[-1:] or ["no output"]
            _OPEN3D_FAILED = f"open3d offscreen renderer failed (exit {proc.returncode}): {tail[0]}"
            raise RuntimeError(_OPEN3D_FAILED)
        return np.load(out)


# ----------------------------------------------------------------------------------------------
# open3d ray casting (Embree on the CPU): deterministic, no graphics stack
# ----------------------------------------------------------------------------------------------
def _pinhole(center, eye, up, fov_deg, width, height):
    """Camera basis and the (H, W, 6) rays of a pinhole camera (vertical field of view)."""
    f = (center - eye) / np.linalg.norm(center - eye)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    t = np.tan(np.radians(fov_deg) / 2)
    aspect = width / height
    xs = ((np.arange(width) + 0.5) / width * 2 - 1) * t * aspect
    ys = (1 - (np.arange(height) + 0.5) / height * 2) * t
    d = f[None, None] + xs[None, :, None] * r[None, None] + ys[:, None, None] * u[None, None]
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    rays = np.concatenate([np.broadcast_to(eye, d.shape), d], axis=2).astype(np.float32)
    return (f, r, u, t, aspect), rays


def _draw_segments(img, depth, segs, eye, basis, width, height, line_width, color=LINE_COLOR):
    """Paint the visible parts of ``segs`` (depth-tested against the ray-cast ``depth``)."""
    f, r, u, t, aspect = basis
    if len(segs) == 0:
        return
    a, b = segs[:, 0], segs[:, 1]

    def project(p):
        q = p - eye
        z = q @ f
        x = (q @ r) / (z * t * aspect)
        y = (q @ u) / (z * t)
        return np.stack([(x + 1) / 2 * width - 0.5, (1 - y) / 2 * height - 0.5], axis=-1), np.linalg.norm(q, axis=-1)

    pa, _ = project(a)
    pb, _ = project(b)
    n = np.clip(np.ceil(np.linalg.norm(pb - pa, axis=1) * 2).astype(int) + 1, 2, 4 * max(width, height))
    seg_id = np.repeat(np.arange(len(segs)), n)
    start = np.cumsum(n) - n
    s = (np.arange(n.sum()) - np.repeat(start, n)) / np.repeat(n - 1, n)
    pts = a[seg_id] + s[:, None] * (b[seg_id] - a[seg_id])
    pix, dist = project(pts)
    j = np.round(pix[:, 0]).astype(int)
    i = np.round(pix[:, 1]).astype(int)
    inside = (i >= 0) & (i < height) & (j >= 0) & (j < width)
    i, j, dist = i[inside], j[inside], dist[inside]
    # visible when not behind the surface seen at that pixel (or its neighbours: lines lie on it)
    tol = 2e-3 * float(np.nanmax(np.where(np.isfinite(depth), depth, np.nan))) if np.isfinite(depth).any() else 0.0
    finite = np.where(np.isfinite(depth), depth, -np.inf)
    best = finite.copy()
    for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)):  # background neighbours do not count
        best = np.maximum(best, np.roll(np.roll(finite, di, 0), dj, 1))
    best[~np.isfinite(depth)] = np.inf  # nothing in front of a background pixel
    visible = ~(dist > best[i, j] + tol)
    i, j = i[visible], j[visible]
    rad = max(0.0, line_width / 2)
    k = int(np.ceil(rad))
    for di in range(-k, k + 1):
        for dj in range(-k, k + 1):
            if di * di + dj * dj > rad * rad + 0.26:
                continue
            ii, jj = np.clip(i + di, 0, height - 1), np.clip(j + dj, 0, width - 1)
            img[ii, jj] = np.round(np.asarray(color) * 255).astype(np.uint8)


def render_raycast(scenes: list[dict], width: int = 600, height: int = 600, line_width: float = 2.0,
                   pin_radius: float = 0.02, fov: float = 30.0) -> list[np.ndarray]:
    """The pictures by ray casting with open3d's ``RaycastingScene`` (one ray per pixel):
    each pixel takes the exact colour of the face it hits; lines are depth-tested samples.

    Optional scene keys (``decorate_scene``): ``shade`` (Lambert shading from the hit normals
    under a head light, two-sided, ``SHADE_AMBIENT`` + the rest times |n . l|: faces turned to
    the camera keep their exact label colour), ``invalid`` (per-face bool: those faces are
    hatched with dark diagonal stripes), ``open_segments`` (drawn in ``OPEN_COLOR``)."""
    import open3d as o3d

    bg = np.round(np.asarray(BACKGROUND) * 255).astype(np.uint8)
    pin_c = np.round(np.asarray(PIN_COLOR) * 255).astype(np.uint8)
    out = []
    for sc in scenes:
        V, F, segs, pins = sc["vertices"], sc["faces"], sc["segments"], sc["pins"]
        colors = np.round(face_colors(sc) * 255).astype(np.uint8)
        _, _, _, radius = _camera(V, VIEW_DIRECTIONS[0], fov)
        scene = o3d.t.geometry.RaycastingScene()
        mesh_id = scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)),
                                      o3d.core.Tensor(F.astype(np.uint32)))
        if len(pins):
            ball = o3d.geometry.TriangleMesh.create_sphere(radius=pin_radius * radius, resolution=10)
            bv, bf = np.asarray(ball.vertices), np.asarray(ball.triangles)
            pv = (bv[None] + pins[:, None]).reshape(-1, 3)
            pf = (bf[None] + (np.arange(len(pins)) * len(bv))[:, None, None]).reshape(-1, 3)
            scene.add_triangles(o3d.core.Tensor(pv.astype(np.float32)), o3d.core.Tensor(pf.astype(np.uint32)))
        panels = []
        for direction in VIEW_DIRECTIONS:
            center, eye, up, _ = _camera(V, direction, fov)
            basis, rays = _pinhole(center, eye, up, fov, width, height)
            hit = scene.cast_rays(o3d.core.Tensor(rays))
            t_hit = hit["t_hit"].numpy().astype(np.float64)
            gid = hit["geometry_ids"].numpy()
            pid = hit["primitive_ids"].numpy()
            img = np.empty((height, width, 3), dtype=np.uint8)
            img[:] = bg
            on_mesh = np.isfinite(t_hit) & (gid == mesh_id)
            img[on_mesh] = colors[pid[on_mesh]]
            if bool(np.asarray(sc.get("shade", False))) and on_mesh.any():
                f_dir, r_dir, u_dir = basis[0], basis[1], basis[2]
                light = -f_dir + 0.35 * u_dir - 0.25 * r_dir
                light /= np.linalg.norm(light)
                nrm = hit["primitive_normals"].numpy().astype(np.float64)[on_mesh]
                lam = np.abs(nrm @ light) / np.maximum(np.linalg.norm(nrm, axis=1), 1e-300)
                k = SHADE_AMBIENT + (1 - SHADE_AMBIENT) * np.clip(lam, 0, 1)
                img[on_mesh] = np.round(img[on_mesh] * k[:, None]).astype(np.uint8)
            invalid = np.asarray(sc.get("invalid", np.zeros(0, dtype=bool)), dtype=bool)
            if len(invalid) == len(F) and invalid.any():
                ii, jj = np.indices((height, width))
                stripe = ((ii + jj) // 3) % 3 == 0
                mark = on_mesh & stripe & invalid[np.where(on_mesh, pid, 0)]
                img[mark] = np.round(img[mark] * 0.3).astype(np.uint8)
            on_pin = np.isfinite(t_hit) & (gid != mesh_id)
            depth = np.where(np.isfinite(t_hit), t_hit, np.inf)
            _draw_segments(img, depth, segs, eye, basis, width, height,
                           line_width * float(np.asarray(sc.get("line_scale", 1.0))))
            open_segs = np.asarray(sc.get("open_segments", np.zeros((0, 2, 3))), dtype=np.float64).reshape(-1, 2, 3)
            _draw_segments(img, depth, open_segs, eye, basis, width, height, line_width * 1.5, color=OPEN_COLOR)
            img[on_pin] = pin_c  # pins above the lines
            panels.append(img)
        out.append(np.concatenate(panels, axis=1))
    return out


# ----------------------------------------------------------------------------------------------
# matplotlib fallback
# ----------------------------------------------------------------------------------------------
def render_matplotlib(scenes: list[dict], width: int = 600, height: int = 600, line_width: float = 2.0,
                      pin_radius: float = 0.02) -> list[np.ndarray]:
    """The same pictures with mpl_toolkits.mplot3d (painter's algorithm; no graphics stack)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    dpi = 100
    out = []
    for sc in scenes:
        V, F = sc["vertices"], sc["faces"]
        fig = plt.figure(figsize=(3 * width / dpi, height / dpi), dpi=dpi)
        fig.patch.set_facecolor(BACKGROUND)
        colors = face_colors(sc)
        lo, hi = V.min(0), V.max(0)
        center, ext = 0.5 * (lo + hi), (hi - lo)
        half = 0.5 * float(np.max(ext)) or 1.0
        for k, direction in enumerate(VIEW_DIRECTIONS):
            ax = fig.add_axes([k / 3, 0, 1 / 3, 1], projection="3d")
            ax.set_facecolor(BACKGROUND)
            d = direction / np.linalg.norm(direction)
            elev = np.degrees(np.arcsin(d[2]))
            azim = np.degrees(np.arctan2(d[1], d[0]))
            ax.view_init(elev=elev, azim=azim)
            ax.set_proj_type("ortho")
            # back faces last-drawn problems: sort faces far-to-near along the view direction
            depth = V[F].mean(1) @ d
            order = np.argsort(depth)
            ax.add_collection3d(Poly3DCollection(V[F][order], facecolors=colors[order],
                                                 edgecolors=colors[order], linewidths=0.2))
            segs = front_segments(V, F, sc["segments"], d)
            if len(segs):
                lifted = segs + d * 2e-3 * half
                ax.add_collection3d(Line3DCollection(lifted, colors=[LINE_COLOR], linewidths=line_width))
            if len(sc["pins"]):
                p = sc["pins"] + d * 0.01 * half
                ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=(pin_radius * 400) ** 2, c=[PIN_COLOR], depthshade=False)
            ax.set_xlim(center[0] - half, center[0] + half)
            ax.set_ylim(center[1] - half, center[1] + half)
            ax.set_zlim(center[2] - half, center[2] + half)
            ax.set_box_aspect((1, 1, 1))
            ax.set_axis_off()
        fig.canvas.draw()
        img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        plt.close(fig)
        out.append(img)
    return out


BACKENDS = ("auto", "raycast", "open3d", "matplotlib")


def render_scenes(scenes: list[dict], backend: str = "auto", timeout: float = 60.0,
                  **kwargs) -> tuple[list[np.ndarray], str, str | None]:
    """Render with ``backend``; returns (images, backend used, why the first choice was not).

    'auto' tries open3d's ray caster, then open3d's offscreen renderer (Filament, in a child
    process, ``timeout`` s per scene), then matplotlib; a named backend is used or fails.
    """
    from relupipe.errors import StageError

    order = ("raycast", "open3d", "matplotlib") if backend == "auto" else (backend,)
    why = []
    for name in order:
        try:
            if name == "raycast":
                images = render_raycast(scenes, **kwargs)
            elif name == "open3d":
                images = render_open3d(scenes, timeout=timeout, **kwargs)
            else:
                images = render_matplotlib(scenes, **kwargs)
            return images, name, "; ".join(why) or None
        except Exception as exc:  # a broken graphics stack: try the next backend
            if backend != "auto" or name == "matplotlib":
                raise StageError(f"{name} renderer failed: {exc}", field="backend") from None
            why.append(f"{name}: {exc}")
    raise AssertionError("unreachable")


def write_png(path, image: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 image as PNG, atomically."""
    from PIL import Image

    from relupipe.atomic import atomic_open

    with atomic_open(path, "wb") as fh:
        Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(fh, format="PNG")
