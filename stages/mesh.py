"""Close the floored shell into a mesh (thesis 4.1.4, fig. 4.1h): Poisson surface
reconstruction, or alpha shapes, tried in a configurable fallback order. A mesh is
accepted by how well it agrees with the cloud, not by `is_watertight`: the inside test
downstream (generalized winding number) tolerates small holes, so what matters is that
the surface lies on the cloud, the cloud lies on the surface, and it encloses a solid.

Poisson needs outward normals; Open3D estimates them unoriented. A cloud merged from
cameras says which camera saw each point (`camera`, `viewpoints`): a surface seen from a
camera faces it, so each normal is turned towards its camera, the floor's (camera -1)
point down, and a neighbour vote weighted by how squarely each point was seen settles the
grazing ones. Without cameras (a `pointcloud` source) the orientation is propagated over
the surface (Open3D's tangent-plane graph) and the whole set flipped if most point inward;
on squeezed, dented doughs that propagation flips whole regions, and Poisson then grows
lobes far off the cloud (11 % of simulated states failed acceptance that way).
Poisson runs with n_threads=1: with more it segfaults at random (Open3D #6828).

Alpha shapes are computed here from scipy's Delaunay tetrahedra rather than by Open3D,
whose version in 0.20 logs "invalid tetra" and returns a truncated mesh on some clouds
and orients its triangles inconsistently, which breaks both volume and winding number.
Taking each boundary face from its tetrahedron gives a consistent outward orientation.
Note that on a surface-only cloud alpha must exceed about half the dough's thickness,
or the interior tetrahedra drop out and the shape is a hollow skin.

`carved` (the default's first method) is Poisson told what the cameras saw through
(`stages/lib/volume.py`): given the `scene` (the cropped cloud, platform and table
included, with the camera of every point), the air along every camera ray is cut out of
the Poisson solid, wherever it is no closer than `carve_keep` to an observed dough point,
and Poisson runs again with the cut's boundary added as oriented points. On the simulated
rig the worst states were squeezed doughs whose finger dents, pockets and the space under
an overhanging bulge Poisson had filled (the volume up to 9 % high, IoU 0.88); what the
cameras saw through is most of that. Without a scene (a `pointcloud` source) the method
is skipped and Poisson is the first.

A state keeps every accepted reconstruction (`alternatives`), so that `choose`, given the
episode's volume (`volume_prior`: Play-Doh keeps its volume through a squeeze), can prefer
the one that agrees with the episode's other states."""

from typing import Literal

import numpy as np
import point_cloud_utils as pcu
from pydantic import Field
from scipy.spatial import ConvexHull, Delaunay, QhullError, cKDTree

from doughbuild.stage import StageParams
from stages.lib.cloud import o3d_cloud, open3d, points_of, surface_spacing
from stages.lib.volume import Grid, boundary_samples, carve, grow, seen_free
from doughbuild.stage import StageError


class MeshParams(StageParams):
    methods: list[Literal["carved", "poisson", "alpha"]] = Field(
        ["carved", "poisson", "alpha"], min_length=1,
        description="reconstructions to try, in order, until one is accepted; carved: Poisson with the air the "
        "cameras saw through cut out (needs the scene input; skipped without it)",
    )
    alternatives: int = Field(
        2, ge=1, description="keep trying until this many are accepted: the candidates `choose` picks from by volume"
    )
    poisson_depth: int = Field(
        6, ge=1, le=12, description="Poisson octree depth (RoboCraft's value, which the thesis used)"
    )
    poisson_scale: float = Field(1.1, gt=1, description="Poisson bounding cube over the cloud's bounding box")
    density_quantile: float = Field(
        0.0, ge=0, lt=1,
        description="drop Poisson vertices below this density quantile; 0: keep all (trimming opens the surface)",
    )
    normal_neighbors: int = Field(30, ge=3, description="neighbours for normal estimation")
    orient_neighbors: int = Field(
        15, ge=3, description="neighbours that vote on a normal's orientation (or, without cameras, propagate it)"
    )
    orient_by_camera: bool = Field(
        True, description="turn normals towards the camera that saw each point, where the cloud says which"
    )
    alphas: list[float] = Field(
        [0.01, 0.015, 0.02, 0.03], min_length=1, description="alpha values (m) tried in order"
    )
    max_cloud_to_mesh: float = Field(0.003, gt=0, description="accept: 95th percentile cloud-to-mesh distance at most this, m")
    max_mesh_to_cloud: float = Field(
        0.005, gt=0,
        description="accept: 95th percentile mesh-to-cloud distance at most this, m (4 mm rejected a good mesh, "
        "IoU 0.94, of a dough pierced to the platform: no camera sees the lower walls of the holes)",
    )
    spacing_allowance: float = Field(
        1.5, gt=0, description="or at most this many cloud point spacings, where that is more (sparse clouds)"
    )
    max_boundary_edges: float = Field(
        0.02, ge=0,
        description="accept: at most this share of open edges (winding numbers stay right with a few % missing)",
    )
    min_solidity: float = Field(
        0.2, ge=0, le=1, description="accept: volume over convex-hull volume at least this (rejects hollow skins)"
    )
    agreement_samples: int = Field(5000, ge=100, description="mesh surface samples for the mesh-to-cloud distance")
    carve_voxel: float = Field(0.001, gt=0, description="carved: voxel of the free-space grid, m")
    carve_margin: float = Field(
        0.002, ge=0, description="carved: a ray stops this short of the point it saw (depth noise), m"
    )
    carve_keep: float = Field(
        0.002, ge=0, description="carved: never cut within this of an observed dough point (the measured surface), m"
    )
    carve_reach: float = Field(
        0.0015, ge=0,
        description="carved: the seen free space grows this far around the rays, which lie about a point spacing "
        "apart, m; more cuts true dough beside grazing rays (3 mm did, by 3-10 % of the volume)",
    )
    carve_min_volume: float = Field(5e-8, ge=0, description="carved: ignore cut pieces smaller than this, m³")


def camera_oriented(points: np.ndarray, normals: np.ndarray, camera: np.ndarray, viewpoints: np.ndarray,
                    neighbors: int, votes: int = 2) -> np.ndarray:
    """Normals turned towards the camera that saw each point; floor points (camera -1) down."""
    seen = camera >= 0
    view = np.tile([0.0, 0.0, -1.0], (len(points), 1))
    view[seen] = viewpoints[camera[seen]] - points[seen]
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    cosine = np.einsum("ij,ij->i", normals, view)
    normals = normals * np.where(cosine < 0, -1.0, 1.0)[:, None]
    normals[~seen] = [0.0, 0.0, -1.0]
    # A point seen at a grazing angle may get either sign from noise; its neighbours, weighted
    # by how squarely they were seen, outvote it.
    weight = np.where(seen, np.abs(cosine), 1.0)
    _, near = cKDTree(points).query(points, k=min(neighbors, len(points)))
    for _ in range(votes):
        vote = np.einsum("ij,ikj->i", normals, normals[near] * weight[near][:, :, None])
        normals = normals * np.where(vote < 0, -1.0, 1.0)[:, None]
    return normals


def outward_normals(points: np.ndarray, params: MeshParams, camera: np.ndarray | None = None,
                    viewpoints: np.ndarray | None = None) -> "open3d.geometry.PointCloud":  # noqa: F821
    o3d = open3d()
    pcd = o3d_cloud(points)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(params.normal_neighbors))
    if camera is not None:  # cameras_of gives both or neither
        normals = camera_oriented(points, np.asarray(pcd.normals), camera, viewpoints, params.orient_neighbors)
        pcd.normals = o3d.utility.Vector3dVector(normals)
        return pcd
    pcd.orient_normals_consistent_tangent_plane(params.orient_neighbors)
    normals = np.asarray(pcd.normals)
    if np.mean(np.einsum("ij,ij->i", points - points.mean(axis=0), normals) > 0) < 0.5:
        pcd.normals = o3d.utility.Vector3dVector(-normals)
    return pcd


def poisson_of(points: np.ndarray, normals: np.ndarray, params: MeshParams) -> tuple[np.ndarray, np.ndarray]:
    """Poisson of an oriented cloud."""
    o3d = open3d()
    pcd = o3d_cloud(points)
    pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        pcd, depth=params.poisson_depth, scale=params.poisson_scale, n_threads=1,
    )
    if params.density_quantile > 0:
        densities = np.asarray(densities)
        mesh.remove_vertices_by_mask(densities < np.quantile(densities, params.density_quantile))
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


def poisson(points: np.ndarray, params: MeshParams, camera=None, viewpoints=None) -> tuple[np.ndarray, np.ndarray]:
    normals = np.asarray(outward_normals(points, params, camera, viewpoints).normals)
    return poisson_of(points, normals, params)


def carved(points: np.ndarray, normals: np.ndarray, camera: np.ndarray | None, solid: tuple[np.ndarray, np.ndarray],
           scene: dict, params: MeshParams, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict] | None:
    """The Poisson solid with the seen free space cut out, as Poisson of the cloud plus the
    cut's boundary; with the points it ran on and what was cut. None when nothing was cut.

    Only points some camera saw (camera >= 0) protect the surface near them; the floor's
    are a guess, and those that fall in the cut go."""
    vertices, faces = solid
    grid = Grid(vertices.min(axis=0), vertices.max(axis=0), params.carve_voxel)
    inside = pcu.triangle_soup_fast_winding_number(vertices, faces.astype(np.int64), grid.centres()) > 0.5
    inside = inside.reshape(grid.shape)
    free = seen_free(grid, scene["points"], scene["camera"], scene["viewpoints"], params.carve_margin)
    free = grow(free, params.carve_reach, grid.step)
    observed = points if camera is None else points[camera >= 0]
    cut = carve(grid, inside, free, observed, params.carve_keep, params.carve_min_volume)
    info = {"carved_m3": float(cut.sum() * grid.step**3), "rays": int((scene["camera"] >= 0).sum())}
    if not cut.any():
        return None
    extra, extra_normals = boundary_samples(grid, inside & ~cut, cut, spacing)
    index = grid.flat(points)
    near_cut = grow(cut, grid.step, grid.step).ravel()
    kept = (index < 0) | ~near_cut[np.maximum(index, 0)]
    info["carve_points"] = len(extra)
    info["points_dropped"] = int((~kept).sum())
    augmented = np.vstack([points[kept], extra])
    return (*poisson_of(augmented, np.vstack([normals[kept], extra_normals]), params), augmented, info)


# Faces of a positively oriented tetrahedron (a, b, c, d), each wound to face away from
# the vertex it omits.
TETRA_FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def alpha_shape(points: np.ndarray, alpha: float, tetrahedra: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b, c, d = (points[tetrahedra[:, k]] for k in range(4))
    u, v, w = b - a, c - a, d - a
    six_volume = np.einsum("ij,ij->i", u, np.cross(v, w))
    with np.errstate(divide="ignore", invalid="ignore"):
        center = (
            np.einsum("i,ij->ij", np.einsum("ij,ij->i", u, u), np.cross(v, w))
            + np.einsum("i,ij->ij", np.einsum("ij,ij->i", v, v), np.cross(w, u))
            + np.einsum("i,ij->ij", np.einsum("ij,ij->i", w, w), np.cross(u, v))
        ) / (2 * six_volume[:, None])
        radius = np.linalg.norm(center, axis=1)
    keep = (np.abs(six_volume) > 0) & (radius < alpha)
    kept = tetrahedra[keep].copy()
    negative = six_volume[keep] < 0
    kept[negative] = kept[negative][:, [1, 0, 2, 3]]
    faces = kept[:, TETRA_FACES].reshape(-1, 3)
    # A face shared by two kept tetrahedra is interior; the boundary is the faces seen once.
    _, first, counts = np.unique(np.sort(faces, axis=1), axis=0, return_index=True, return_counts=True)
    faces = faces[np.sort(first[counts == 1])]
    used, faces = np.unique(faces, return_inverse=True)
    return points[used], faces.reshape(-1, 3)


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Divergence-theorem volume: negative when the faces are wound inward.

    Taken about the vertices' centroid: on a mesh with a small hole the sum is the volume of
    the cone from the reference point over the hole off, and the dough sits half a metre
    from the base frame's origin, where a 1 mm² hole in a Poisson mesh had cost 20 %."""
    centre = vertices.mean(axis=0)
    a, b, c = (vertices[faces[:, k]] - centre for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


def surface_samples(vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    tri = vertices[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(faces), size=count, p=area / area.sum())
    r1, r2 = rng.random((2, count))
    s = np.sqrt(r1)
    weights = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return np.einsum("ij,ijk->ik", weights, tri[pick])


def assess(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, params: MeshParams, rng,
           tree: cKDTree, volume: float) -> dict:
    """Agreement with the cloud (`tree` is the cloud's) and closedness, as JSON-able metrics
    (lengths in mm); `volume` is the mesh's signed volume."""
    to_mesh, _, _ = pcu.closest_points_on_mesh(points, vertices, faces.astype(np.int64))
    to_cloud, _ = tree.query(surface_samples(vertices, faces, params.agreement_samples, rng))
    # Each undirected edge as one int64 (low * n + high): a 1-D unique is ~10x cheaper than rows.
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64), axis=1)
    _, edge_counts = np.unique(edges[:, 0] * len(vertices) + edges[:, 1], return_counts=True)
    return {
        "cloud_to_mesh_mean_mm": float(np.mean(to_mesh) * 1000),
        "cloud_to_mesh_p95_mm": float(np.quantile(to_mesh, 0.95) * 1000),
        "mesh_to_cloud_mean_mm": float(np.mean(to_cloud) * 1000),
        "mesh_to_cloud_p95_mm": float(np.quantile(to_cloud, 0.95) * 1000),
        "boundary_edge_fraction": float(np.mean(edge_counts == 1)),
        "watertight": bool(np.all(edge_counts == 2)),  # trimesh's definition: every edge in two faces
        "volume_m3": volume,
        "solidity": volume / ConvexHull(vertices).volume,
    }


def rejection(metrics: dict, params: MeshParams, cloud_spacing: float) -> str | None:
    """Why a mesh is not usable, or None if it is.

    A sparse cloud earns looser distance limits: even a perfect mesh's surface lies up to
    half a spacing from the nearest of 1024 points, and their noise is smoothed over a
    wider area; a dense cloud is held to the limits in metres."""
    allowance = params.spacing_allowance * cloud_spacing
    for name, limit in (("cloud_to_mesh", params.max_cloud_to_mesh), ("mesh_to_cloud", params.max_mesh_to_cloud)):
        limit_mm = max(limit, allowance) * 1000
        if metrics[f"{name}_p95_mm"] > limit_mm:
            return f"{name.replace('_', '-')} p95 {metrics[f'{name}_p95_mm']:.2f} mm > {limit_mm:.2f} mm"
    if metrics["boundary_edge_fraction"] > params.max_boundary_edges:
        return f"open edges {metrics['boundary_edge_fraction']:.1%} > {params.max_boundary_edges:.1%}"
    if metrics["solidity"] < params.min_solidity:
        return f"solidity {metrics['solidity']:.2f} < {params.min_solidity:g} (hollow or inside-out)"
    return None


def candidates(points: np.ndarray, params: MeshParams, camera=None, viewpoints=None, scene=None, spacing=None):
    """(method, setting, vertices, faces, support, info) for every reconstruction, in the
    configured order; `support` is the point set the mesh should agree with (None: the
    cloud), `info` what the method reports. A skipped method yields no faces and a reason."""
    tetrahedra = None
    solid, normals = None, None
    for method in params.methods:
        if method in ("poisson", "carved"):
            if solid is None:
                normals = np.asarray(outward_normals(points, params, camera, viewpoints).normals)
                solid = poisson_of(points, normals, params)
            if method == "poisson":
                yield "poisson", params.poisson_depth, *solid, None, {}
                continue
            if scene is None:
                yield "carved", params.poisson_depth, None, None, None, {"skipped": "no scene input with cameras"}
                continue
            cut = carved(points, normals, camera, solid, scene, params, spacing)
            if cut is None:  # nothing seen through the solid: the Poisson solid itself
                yield "carved", params.poisson_depth, *solid, None, {"carved_m3": 0.0}
                continue
            vertices, faces, support, info = cut
            yield "carved", params.poisson_depth, vertices, faces, support, info
            continue
        if tetrahedra is None:
            tetrahedra = Delaunay(points).simplices
        for alpha in params.alphas:
            yield "alpha", alpha, *alpha_shape(points, alpha, tetrahedra), None, {}


def cameras_of(cloud: dict, count: int, name: str = "camera") -> tuple[np.ndarray | None, np.ndarray | None]:
    """The per-point camera indices and the cameras' viewpoints, if the cloud has them."""
    if "camera" not in cloud or "viewpoints" not in cloud:
        return None, None
    camera = np.asarray(cloud["camera"], dtype=np.int64)
    viewpoints = np.asarray(cloud["viewpoints"], dtype=np.float64).reshape(-1, 3)
    if camera.shape != (count,) or camera.max(initial=-1) >= len(viewpoints) or camera.min(initial=0) < -1:
        raise StageError(f"'{name}' must be ({count},) indices into the {len(viewpoints)} viewpoints "
                         f"or -1, got shape {camera.shape}, range [{camera.min(initial=0)}, {camera.max(initial=0)}]")
    return camera, viewpoints


def scene_of(scene: dict | None) -> dict | None:
    """The scene cloud's points, cameras and viewpoints, or None where it cannot cast rays."""
    if scene is None:
        return None
    points = points_of(scene).astype(np.float64)
    camera, viewpoints = cameras_of(scene, len(points), name="scene camera")
    if camera is None:
        return None
    return {"points": points, "camera": camera, "viewpoints": viewpoints}


def mesh(cloud: dict, params: MeshParams, seed: int = 0, scene: dict | None = None) -> dict:
    """Accepted reconstructions of the floored cloud, up to `alternatives`, in the order of
    `methods`; the first is the state's mesh (`vertices`, `faces`), all are kept as
    candidates (`candidate_*`, concatenated, `candidate_vertex_counts` and `_face_counts`
    splitting them) for `choose`."""
    points = points_of(cloud).astype(np.float64)
    tree = cKDTree(points)  # one tree for the spacing and every attempt's agreement
    cloud_spacing = surface_spacing(points, tree=tree)
    camera, viewpoints = cameras_of(cloud, len(points)) if params.orient_by_camera else (None, None)
    rays = scene_of(scene)
    attempts, accepted = [], []
    try:
        for method, setting, vertices, faces, support, info in candidates(points, params, camera, viewpoints,
                                                                          rays, cloud_spacing):
            if faces is None:
                attempts.append({"method": method, "setting": setting, "rejected": None, **info})
                continue
            if len(faces) < 4:
                attempts.append({"method": method, "setting": setting, "rejected": f"{len(faces)} faces"})
                continue
            volume = signed_volume(vertices, faces)
            if volume < 0:
                faces, volume = faces[:, ::-1], -volume
            # The same seed for every attempt, so an attempt's metrics don't depend on its place in the order.
            # A carved mesh's cut lies where no dough was seen: it agrees with the cut's boundary points.
            agree = tree if support is None else cKDTree(support)
            metrics = assess(points, vertices, faces, params, np.random.default_rng(seed), agree, volume)
            reason = rejection(metrics, params, cloud_spacing)
            attempts.append({"method": method, "setting": setting, "rejected": reason, **info,
                             "volume_m3": volume})
            if reason is None:
                accepted.append((method, setting, vertices, faces, metrics, info))
                if len(accepted) == params.alternatives:
                    break
    except QhullError as error:
        raise StageError(f"Delaunay of {len(points)} points failed: {error}") from error
    if not accepted:
        tried = "; ".join(f"{a['method']} {a['setting']}: {a['rejected'] or a.get('skipped')}" for a in attempts)
        raise StageError(f"no reconstruction of {len(points)} points accepted ({tried})")
    method, setting, vertices, faces, metrics, info = accepted[0]
    attrs = {"points_in": len(points), "points_out": len(vertices), "method": method, "setting": setting,
             "normals": "camera" if camera is not None else "propagated",
             **metrics, **info, "faces": len(faces), "cloud_spacing_mm": cloud_spacing * 1000, "attempts": attempts,
             "candidates": [{"method": m, "setting": st, **mt, **inf} for m, st, _, _, mt, inf in accepted]}
    return {"vertices": vertices.astype(np.float32), "faces": faces.astype(np.int32),
            "candidate_vertices": np.concatenate([a[2] for a in accepted]).astype(np.float32),
            "candidate_faces": np.concatenate([a[3] for a in accepted]).astype(np.int32),
            "candidate_vertex_counts": np.array([len(a[2]) for a in accepted], dtype=np.int64),
            "candidate_face_counts": np.array([len(a[3]) for a in accepted], dtype=np.int64),
            "candidate_methods": np.array([a[0] for a in accepted], dtype="U16"),
            "candidate_volumes": np.array([a[4]["volume_m3"] for a in accepted], dtype=np.float64),
            "attrs": attrs}


# --- the episode's volume ------------------------------------------------------------------

class PriorParams(StageParams):
    min_states: int = Field(
        3, ge=2, description="the fewest states (the one judged included) that give a state a prior; fewer: none"
    )


def state_key(part: str) -> tuple:
    state = part.split("/", 1)[-1]
    return (0, int(state), "") if state.isdigit() else (1, 0, state)


def volume_prior(mesh: dict, params: PriorParams, excluded: dict | None = None) -> dict:
    """Episode level: each state's prior volume, the median of the volumes of the episode's
    other states' meshes (Play-Doh keeps its volume through a squeeze; leaving the state
    itself out keeps one wrong state from voting for itself). Reads only `mesh`'s attrs.
    A failed state (in `excluded`) is simply not a voter; NaN where there are too few."""
    volumes = {p: float(a["attrs"]["volume_m3"]) for p, a in mesh.items() if "volume_m3" in a.get("attrs", {})}
    states = sorted(volumes, key=state_key)
    values = np.array([volumes[p] for p in states], dtype=np.float64)
    prior = np.full(len(states), np.nan)
    if len(states) >= params.min_states:
        for i in range(len(states)):
            prior[i] = np.median(np.delete(values, i))
    spread = float(values.max() / values.min() - 1) if len(values) else 0.0
    attrs = {"states": len(states), "median_m3": float(np.median(values)) if len(values) else None,
             "drift": spread, "excluded": sorted(p for parts in (excluded or {}).values() for p in parts)}
    return {"states": np.array(states, dtype="U64"), "volume_m3": values, "prior_m3": prior, "attrs": attrs}


class ChooseParams(StageParams):
    tolerance: float = Field(
        0.03, gt=0, description="a candidate agrees with the episode when |V / prior - 1| is at most this"
    )


def candidate_meshes(mesh: dict) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(method, vertices, faces) of each candidate `mesh` kept, in its order of preference."""
    if "candidate_vertex_counts" not in mesh:  # a mesh artifact without candidates: itself
        return [(str(mesh.get("attrs", {}).get("method", "mesh")), np.asarray(mesh["vertices"]),
                 np.asarray(mesh["faces"]))]
    vertex_end = np.cumsum(mesh["candidate_vertex_counts"])
    face_end = np.cumsum(mesh["candidate_face_counts"])
    out = []
    for i, method in enumerate(mesh["candidate_methods"]):
        v0 = vertex_end[i - 1] if i else 0
        f0 = face_end[i - 1] if i else 0
        out.append((str(method), np.asarray(mesh["candidate_vertices"][v0:vertex_end[i]]),
                    np.asarray(mesh["candidate_faces"][f0:face_end[i]])))
    return out


def choose(mesh: dict, prior: dict, params: ChooseParams, partition: dict) -> dict:
    """State level: the state's mesh among `mesh`'s candidates, preferring one whose volume
    agrees with the episode's other states (`volume_prior`): the first, in `mesh`'s order,
    within `tolerance` of the prior; if none is, the nearest (`agrees` false; qa flags what
    still disagrees). Without a prior (too few states) the first. Attrs are the chosen
    candidate's, as `mesh` gives them, with `prior_m3` and `prior_deviation`."""
    target = f"{partition['episode']}/{partition['state']}"
    states = [str(s) for s in np.asarray(prior["states"])]
    if target not in states:
        raise StageError(f"volume_prior of episode {partition['episode']} has no state {partition['state']} "
                         f"(has {', '.join(states) or 'none'})")
    expected = float(np.asarray(prior["prior_m3"])[states.index(target)])
    attrs = dict(mesh.get("attrs", {}))
    found = candidate_meshes(mesh)
    described = attrs.pop("candidates", None) or [{"method": m} for m, _, _ in found]
    volumes = [abs(signed_volume(np.asarray(v, np.float64), np.asarray(f, np.int64))) for _, v, f in found]
    pick, agrees = 0, None
    known = bool(np.isfinite(expected) and expected > 0)
    if known:
        deviation = [v / expected - 1 for v in volumes]
        agreeing = [i for i, d in enumerate(deviation) if abs(d) <= params.tolerance]
        pick = agreeing[0] if agreeing else int(np.argmin(np.abs(deviation)))
        agrees = bool(agreeing)
    method, vertices, faces = found[pick]
    if pick < len(described):  # the top-level attrs are the first candidate's: swap in the chosen one's
        for key in described[0]:
            attrs.pop(key, None)
        attrs.update(described[pick])
    attrs.update({"method": method, "volume_m3": volumes[pick], "chosen": pick, "candidates_volume_m3": volumes,
                  "prior_m3": expected if known else None,
                  "prior_deviation": volumes[pick] / expected - 1 if known else None, "agrees": agrees,
                  "points_out": len(vertices), "faces": len(faces)})
    return {"vertices": np.asarray(vertices, dtype=np.float32), "faces": np.asarray(faces, dtype=np.int32),
            "attrs": attrs}
