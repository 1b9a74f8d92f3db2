"""Reading the published dataset, normalisation, transitions and augmentation.

This module knows the published zarr layout (the contract written by doughbuild's
publish step) and nothing else: it never imports doughbuild.

Action layout (11 columns, robot base frame, metres):
    0:3   TCP position x, y, z
    3:6   first column of the TCP rotation matrix
    6:9   second column of the TCP rotation matrix (the finger axis: the fingers close
          along it, as in the Panda hand's TCP frame); the third column, the approach
          axis, is col1 x col2
    9     finger width before the grasp
    10    minimum finger width during the grasp
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from . import format as fmt
from .errors import DatasetError
from .gripper import COL1, COL2, POS, WIDTH_BEFORE, WIDTH_MIN, Gripper, finger_lines

CLOUDS = ("volumetric", "shell")
ACTION_SIZE = fmt.ACTION_SIZE
ROTATION_STEPS = 60  # 6 degree steps, as in the thesis (5.3)
SCHEMA_VERSION = fmt.SCHEMA_VERSION   # the published format this loader reads
SPLITS = ("train", "val", "test")


# ----------------------------------------------------------------------------- loading


def resolve_store(path: str | Path) -> Path | str:
    """Accept a vN.zarr directory, a dataset NAME folder holding `latest`, or the
    `latest` file itself; return the vN.zarr directory. The same on S3:
    s3://BUCKET/PREFIX/NAME, .../NAME/latest or .../NAME/vN.zarr gives the vN.zarr URL."""
    url = s3_url(path)
    if url is not None:
        return _resolve_s3(url)
    p = Path(path).expanduser()
    if not p.exists():
        raise DatasetError(f"dataset path {p} does not exist; pass a published vN.zarr, "
                           "its NAME folder, or the NAME/latest file")
    if p.is_dir() and (p / ".zgroup").exists():
        return p
    latest = p if p.is_file() else p / "latest"
    if not latest.is_file():
        raise DatasetError(f"{p} is not a published dataset: expected a vN.zarr directory "
                           "(zarr format 2, with .zgroup) or a NAME folder with a 'latest' file")
    try:
        version = latest.read_text().strip()
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{latest} should be a small text file naming the version (e.g. 'v3'): {e}") from None
    _check_version_name(version, latest)
    store = latest.parent / (version if version.endswith(".zarr") else f"{version}.zarr")
    if not (store / ".zgroup").exists():
        raise DatasetError(f"{latest} names version {version!r}, but {store} is not a zarr "
                           "format 2 group; republish the dataset or fix 'latest'")
    return store


def _check_version_name(version: str, where) -> None:
    if not version or "/" in version or "\n" in version:
        raise DatasetError(f"{where} should contain one version name such as 'v3', not {version[:40]!r}")


# --- published datasets on S3 (doughbuild publish --to s3://...) ---------------------------------
# Credentials, region and endpoint come from the standard AWS variables (AWS_ENDPOINT_URL,
# AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_SESSION_TOKEN, AWS_REGION), which obstore reads.


def s3_url(path) -> str | None:
    """The s3:// URL `path` names, or None for a local path. A Path made from an s3:// text
    (pathlib folds its '//') is taken back as the URL."""
    text = str(path)
    if text.startswith("s3://"):
        return text.rstrip("/")
    if isinstance(path, Path) and text.startswith("s3:/") and len(text) > 4:
        return "s3://" + text[4:].rstrip("/")
    return None


def _s3_store(url: str, read_only: bool = True):
    """An obstore S3Store for s3://BUCKET/PREFIX, configured from the environment."""
    import os
    from datetime import timedelta

    from obstore.store import S3Store

    bucket, _, prefix = url[len("s3://"):].partition("/")
    if not bucket:
        raise DatasetError(f"{url}: no bucket (use s3://BUCKET/PREFIX/NAME)")
    endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL") or ""
    client = {"connect_timeout": timedelta(seconds=10), "timeout": timedelta(seconds=120)}
    if endpoint.startswith("http://"):
        client["allow_http"] = True
    retry = {"max_retries": 4, "retry_timeout": timedelta(seconds=30)}
    try:
        return S3Store(bucket, prefix=prefix.strip("/") or None, client_options=client, retry_config=retry)
    except Exception as e:
        raise DatasetError(f"{url}: cannot configure the S3 client: {e}") from None


def _s3_get(url: str, key: str) -> bytes | None:
    import obstore
    from obstore.exceptions import NotFoundError

    try:
        return bytes(obstore.get(_s3_store(url), key).bytes())
    except (NotFoundError, FileNotFoundError) as e:
        if "NoSuchBucket" in str(e):
            raise DatasetError(f"cannot read {url}/{key}: bucket '{url[5:].split('/')[0]}' does not exist "
                               "(check the name and AWS_ENDPOINT_URL)") from None
        return None
    except DatasetError:
        raise
    except Exception as e:
        msg = str(e).splitlines()[0][:300]
        hint = " (no AWS credentials found: set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY)" \
            if "169.254.169.254" in msg else ""
        raise DatasetError(f"cannot read {url}/{key}{hint}: {msg}") from None


def _resolve_s3(url: str) -> str:
    head, _, last = url.rpartition("/")
    if last.endswith(".zarr"):
        if _s3_get(url, ".zgroup") is None:
            raise DatasetError(f"{url} is not a published dataset: it has no .zgroup (zarr format 2)")
        if _s3_get(url, ".zmetadata") is None:
            raise DatasetError(f"{url} is incomplete (no .zmetadata: its publish did not finish); use NAME or "
                               "NAME/latest, which only ever name a complete version")
        return url
    base = head if last == "latest" else url
    raw = _s3_get(base, "latest")
    if raw is None:
        raise DatasetError(f"{base} is not a published dataset: there is no {base}/latest (pass "
                           "s3://BUCKET/PREFIX/NAME, NAME/latest or NAME/vN.zarr)")
    version = raw.decode(errors="replace").strip()
    _check_version_name(version, f"{base}/latest")
    store = f"{base}/{version if version.endswith('.zarr') else version + '.zarr'}"
    if _s3_get(store, ".zmetadata") is None:
        raise DatasetError(f"{base}/latest names version {version!r}, but {store} is not a complete zarr "
                           "format 2 group; republish the dataset or fix 'latest'")
    return store


def open_group(location: Path | str):
    """The published zarr group at a local vN.zarr folder or an s3:// vN.zarr URL, read-only."""
    import zarr

    url = s3_url(location)
    if url is None:
        return zarr.open_group(str(location), mode="r")
    from zarr.storage import ObjectStore

    return zarr.open_group(store=ObjectStore(_s3_store(url), read_only=True), mode="r", zarr_format=2)


@dataclass
class PublishedDataset:
    """The published arrays, held in RAM (dense clouds are read on demand)."""

    path: Path | str           # a vN.zarr folder, or its s3:// URL
    shell: np.ndarray          # (S, N, 3) float32, metres
    volumetric: np.ndarray     # (S, N, 3) float32, metres
    action: np.ndarray         # (S, 11) float32, NaN where has_action is false
    has_action: np.ndarray     # (S,) bool
    episode_ends: np.ndarray   # (E,) int64, cumulative
    episode_name: np.ndarray   # (E,) str
    split: np.ndarray          # (E,) str: "train" / "test" ("mixed" under a per-sample split)
    session: np.ndarray        # (E,) str
    state_index: np.ndarray    # (S,) int
    platform_centre: np.ndarray  # (3,) float64
    attrs: dict = field(default_factory=dict)
    dense_offsets: np.ndarray | None = None  # (S+1,) int64
    row_split: np.ndarray | None = None      # (S,) str, meta/state_split; else each episode's split

    @property
    def n_states(self) -> int:
        return len(self.has_action)

    @property
    def n_points(self) -> int:
        return self.volumetric.shape[1]

    @property
    def gripper(self) -> Gripper:
        """The finger geometry (root attribute `gripper`), metres; a DatasetError naming
        the dataset when an older publisher left it out."""
        return Gripper.from_attrs(self.attrs, str(self.path))

    def clouds(self, cloud: str) -> np.ndarray:
        if cloud not in CLOUDS:
            raise DatasetError(f"unknown cloud {cloud!r}; choose one of {', '.join(CLOUDS)}")
        return self.shell if cloud == "shell" else self.volumetric

    @property
    def episode_of_state(self) -> np.ndarray:
        return np.searchsorted(self.episode_ends, np.arange(self.n_states), side="right")

    def episode_ranges(self, split: str | None = None) -> list[tuple[str, int, int]]:
        """(name, first state, one past last state) per episode, optionally of one split."""
        starts = np.concatenate([[0], self.episode_ends[:-1]])
        return [(str(n), int(a), int(b)) for n, a, b, s in
                zip(self.episode_name, starts, self.episode_ends, self.split)
                if split is None or s == split]

    def state_split(self) -> np.ndarray:
        """Split of every state: meta/state_split if published, else its episode's split."""
        return self.row_split if self.row_split is not None else self.split[self.episode_of_state]

    @property
    def split_mode(self) -> str:
        return "sample" if "mixed" in set(self.split) else "episode"

    def transitions(self, split: str) -> np.ndarray:
        """Row indices i of transitions (state i, action i, state i+1) in a split."""
        return np.flatnonzero(self.has_action & (self.state_split() == split))

    def states(self, split: str, inputs_only: bool = False) -> np.ndarray:
        keep = self.state_split() == split
        if inputs_only:
            keep &= self.has_action
        return np.flatnonzero(keep)

    def dense(self, i: int) -> np.ndarray:
        """The dense volumetric cloud of state i (read from the store on demand)."""
        if self.dense_offsets is None:
            raise DatasetError(f"{self.path} has no dense/points; the resampling floor needs it")
        g = open_group(self.path)
        a, b = int(self.dense_offsets[i]), int(self.dense_offsets[i + 1])
        return np.asarray(g["dense/points"][a:b], dtype=np.float32)

    def summary(self) -> dict:
        return {
            "path": str(self.path),
            "schema_version": self.attrs.get("schema_version"),
            "states": self.n_states,
            "points": self.n_points,
            "episodes": len(self.episode_ends),
            "split_mode": self.split_mode,
            "train_episodes": int((self.split == "train").sum()),
            "test_episodes": int((self.split == "test").sum()),
            "train_transitions": len(self.transitions("train")),
            "test_transitions": len(self.transitions("test")),
            "platform_centre": self.platform_centre.tolist(),
            "gripper": self.attrs.get("gripper"),
        }


def _read(group, name: str, path: Path) -> np.ndarray:
    try:
        return np.asarray(group[name][...])
    except KeyError:
        raise DatasetError(f"{path} lacks array {name!r} required by the published format") from None


def _has(group, name: str) -> bool:
    head, _, tail = name.partition("/")
    return head in group and tail in group[head]


def load_dataset(path: str | Path) -> PublishedDataset:
    """Load a published dataset into RAM and check it against the format (doughtrain.format).

    The root attribute `gripper` is checked here when present; models and evaluations
    that need the finger geometry read `ds.gripper`, which names the dataset and the
    attribute when it is absent (datasets published before it was added)."""
    store = resolve_store(path)
    try:
        g = open_group(store)
    except Exception as e:  # zarr raises several types for a broken store
        raise DatasetError(f"cannot open {store} as a zarr group: {e}") from None
    attrs = dict(g.attrs)
    version = attrs.get("schema_version")
    if isinstance(version, int) and version > SCHEMA_VERSION:
        raise DatasetError(f"{store} has schema_version {version}; this doughtrain reads version "
                           f"{SCHEMA_VERSION}; update doughtrain")
    arrays = {name: _read(g, name, store) for name in fmt.REQUIRED_ARRAYS}
    for name in fmt.ARRAYS:
        if name not in arrays and _has(g, name) and name != "dense/points":
            arrays[name] = np.asarray(g[name][...])
    for name, a in arrays.items():
        if a.ndim != len(fmt.ARRAYS[name]):
            raise DatasetError(f"{store}: {name} has {a.ndim} dimensions, the format has "
                               f"{len(fmt.ARRAYS[name])} ({', '.join(fmt.ARRAYS[name])})")
    shell = arrays["data/shell"].astype(np.float32)
    vol = arrays["data/volumetric"].astype(np.float32)
    action = arrays["data/action"].astype(np.float32)
    has_action = arrays["data/has_action"].astype(bool)
    ends = arrays["meta/episode_ends"].astype(np.int64)
    names = arrays["meta/episode_name"].astype(str)
    split = arrays["meta/split"].astype(str)
    row_split = arrays["meta/state_split"].astype(str) if "meta/state_split" in arrays else None
    session = arrays["meta/session"].astype(str) if "meta/session" in arrays else np.array([""] * len(ends))
    state_index = (arrays["meta/state_index"].astype(np.int64) if "meta/state_index" in arrays
                   else np.zeros(len(has_action), np.int64))
    offsets = arrays["dense/offsets"].astype(np.int64) if "dense/offsets" in arrays else None

    S = len(has_action)
    for name, arr, shape in (("data/shell", shell, (S, None, 3)), ("data/volumetric", vol, (S, None, 3)),
                             ("data/action", action, (S, ACTION_SIZE))):
        if arr.ndim != len(shape) or any(want is not None and got != want for got, want in zip(arr.shape, shape)):
            raise DatasetError(f"{store}: {name} has shape {arr.shape}, expected "
                               f"({', '.join('N' if s is None else str(s) for s in shape)}) with S={S}")
    if shell.shape[1] != vol.shape[1]:
        raise DatasetError(f"{store}: data/shell has {shell.shape[1]} points per state but "
                           f"data/volumetric has {vol.shape[1]}")
    if len(ends) == 0 or ends[-1] != S or np.any(np.diff(ends) <= 0):
        raise DatasetError(f"{store}: meta/episode_ends must be increasing and end at S={S}, got {ends[-3:]}")
    if len(names) != len(ends) or len(split) != len(ends):
        raise DatasetError(f"{store}: meta/episode_name and meta/split need one entry per episode ({len(ends)})")
    bad = sorted(set(split) - {"train", "test", "mixed"})
    if bad:
        raise DatasetError(f"{store}: meta/split has values {bad}; only 'train', 'test' (and 'mixed' with "
                           "meta/state_split) are allowed")
    if row_split is None and "mixed" in set(split):
        raise DatasetError(f"{store}: meta/split has 'mixed' episodes but there is no meta/state_split")
    if row_split is not None and (len(row_split) != S or set(row_split) - {"train", "test"}):
        raise DatasetError(f"{store}: meta/state_split needs S={S} entries of 'train' or 'test'")
    layout = attrs.get("action_layout")
    if layout is not None and list(layout) != fmt.ACTION_LAYOUT:
        raise DatasetError(f"{store}: root attribute action_layout is {layout}; doughtrain reads "
                           f"{fmt.ACTION_LAYOUT}")
    last = np.zeros(S, bool)
    last[ends - 1] = True
    if np.any(has_action & last):
        raise DatasetError(f"{store}: data/has_action is true on the last state of an episode")
    if not np.all(np.isfinite(action[has_action])):
        raise DatasetError(f"{store}: data/action has NaN where data/has_action is true")
    if "platform_centre" not in attrs:
        raise DatasetError(f"{store}: root attribute 'platform_centre' is missing (needed for augmentation)")
    if attrs.get("units", "m") != "m":
        raise DatasetError(f"{store}: units are {attrs['units']!r}; this loader expects metres ('m')")
    if offsets is not None and len(offsets) != S + 1:
        raise DatasetError(f"{store}: dense/offsets has {len(offsets)} entries, expected S+1={S + 1}")
    if "gripper" in attrs:
        Gripper.from_attrs(attrs, str(store))   # a malformed attribute fails at load time
    return PublishedDataset(
        path=store, shell=shell, volumetric=vol, action=action, has_action=has_action,
        episode_ends=ends, episode_name=names, split=split, session=session, state_index=state_index,
        platform_centre=np.asarray(attrs["platform_centre"], np.float64), attrs=attrs, dense_offsets=offsets,
        row_split=row_split)


def validation_episodes(ds: PublishedDataset, fraction: float, seed: int = 0) -> set[str]:
    """Names of the training episodes held out for validation (model selection).

    Each episode's draw depends only on its name and the seed (as the publisher's split),
    so adding episodes never moves existing ones; at least one episode is held out when
    fraction > 0 and there are two or more training episodes. Under a per-sample split
    the episodes are 'mixed' and the validation rows are the training rows of the drawn
    episodes (they share episodes with test rows: selection there is not clean)."""
    pool = [str(n) for n, s in zip(ds.episode_name, ds.split) if s in ("train", "mixed")]
    if fraction <= 0 or len(pool) < 2:
        return set()
    u = {n: int.from_bytes(hashlib.blake2b(f"val:{seed}:{n}".encode(), digest_size=8).digest(), "big") / 2 ** 64
         for n in pool}
    chosen = {n for n in pool if u[n] < fraction}
    if not chosen:
        chosen = {min(pool, key=u.get)}
    if len(chosen) == len(pool):
        chosen.discard(max(pool, key=u.get))
    return chosen


def row_splits(ds: PublishedDataset, val_fraction: float, val_seed: int = 0) -> np.ndarray:
    """(S,) 'train' / 'val' / 'test' for every state: the published split with the
    validation episodes' training rows moved to 'val'."""
    rows = ds.state_split().astype(object).copy()
    val = validation_episodes(ds, val_fraction, val_seed)
    if val:
        in_val = np.isin(ds.episode_name[ds.episode_of_state], sorted(val))
        rows[in_val & (rows == "train")] = "val"
    return rows.astype(str)


# ----------------------------------------------------------------------- normalisation


@dataclass(frozen=True)
class Normaliser:
    """One similarity transform for the whole dataset: x_n = (x - centre) / scale.

    centre is the platform centre (a point on the augmentation's rotation axis and in
    its mirror plane), scale the largest distance of a training point from it, so every
    training cloud and every augmented copy lies in the unit sphere. A single transform
    (not per cloud) keeps the dough's pose relative to the gripper and the size change a
    squeeze causes, and is inverted exactly for predictions in metres. Action positions
    are mapped like points, finger widths are divided by scale, rotation columns stay.
    """

    centre: tuple[float, float, float]
    scale: float

    def points(self, x):
        return (x - _like(self.centre, x)) / self.scale

    def points_to_metres(self, x):
        return x * self.scale + _like(self.centre, x)

    def action(self, a):
        out = a.clone() if isinstance(a, torch.Tensor) else np.array(a, copy=True)
        out[..., POS] = (a[..., POS] - _like(self.centre, a)) / self.scale
        out[..., WIDTH_BEFORE] = a[..., WIDTH_BEFORE] / self.scale
        out[..., WIDTH_MIN] = a[..., WIDTH_MIN] / self.scale
        return out

    def action_to_metres(self, a):
        out = a.clone() if isinstance(a, torch.Tensor) else np.array(a, copy=True)
        out[..., POS] = a[..., POS] * self.scale + _like(self.centre, a)
        out[..., WIDTH_BEFORE] = a[..., WIDTH_BEFORE] * self.scale
        out[..., WIDTH_MIN] = a[..., WIDTH_MIN] * self.scale
        return out

    def chamfer_to_mm2(self, cd):
        """A Chamfer value (squared distances) in normalised units -> mm^2."""
        return cd * (self.scale * 1000.0) ** 2

    def to_dict(self) -> dict:
        return {"centre": list(self.centre), "scale": self.scale}

    @classmethod
    def from_dict(cls, d: dict) -> "Normaliser":
        return cls(tuple(float(c) for c in d["centre"]), float(d["scale"]))


def _like(v, x):
    if isinstance(x, torch.Tensor):
        return torch.as_tensor(v, dtype=x.dtype, device=x.device)
    return np.asarray(v, dtype=x.dtype)


def fit_normaliser(ds: PublishedDataset, cloud: str) -> Normaliser:
    centre = ds.platform_centre
    train = ds.states("train")
    if len(train) == 0:
        raise DatasetError(f"{ds.path}: no state has split 'train'; republish with training episodes")
    pts = ds.clouds(cloud)[train].reshape(-1, 3).astype(np.float64)
    scale = float(np.sqrt(((pts - centre) ** 2).sum(-1).max()))
    return Normaliser(tuple(float(c) for c in centre), scale)


# ------------------------------------------------------------------------ augmentation


def random_transforms(n: int, generator: torch.Generator, rotation_steps: int = ROTATION_STEPS,
                      mirror: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """n random augmentations: (n,3,3) linear maps T = R_z(k * 360/steps) @ M^m and the
    (n,) bool mirror flags m, with M = diag(-1, 1, 1) (mirror in the YZ plane).

    In normalised coordinates the platform centre is the origin, so T acts directly."""
    k = torch.randint(rotation_steps, (n,), generator=generator) if rotation_steps > 1 else torch.zeros(n, dtype=torch.long)
    m = torch.randint(2, (n,), generator=generator).bool() if mirror else torch.zeros(n, dtype=torch.bool)
    return make_transforms(k.double() * (2 * math.pi / max(rotation_steps, 1)), m)


def make_transforms(angle: torch.Tensor, mirrored: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    c, s = torch.cos(angle), torch.sin(angle)
    T = torch.zeros(len(angle), 3, 3, dtype=torch.float64)
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1], T[:, 2, 2] = c, -s, s, c, 1.0
    T[:, :, 0] = torch.where(mirrored[:, None], -T[:, :, 0], T[:, :, 0])  # R @ diag(-1,1,1)
    return T.float(), mirrored


def transform_points(points: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """(B,N,3) normalised points, (B,3,3) -> T p for every point."""
    return points @ T.to(points).transpose(1, 2)


def transform_action(action: torch.Tensor, T: torch.Tensor, mirrored: torch.Tensor) -> torch.Tensor:
    """Apply the same map to a (B,11) normalised action.

    Position and both rotation columns are multiplied by T. A mirror has det T = -1, so
    [T c1, T c2, T c1 x T c2] would not be the mirrored gripper: (T c1) x (T c2) =
    -T (c1 x c2) flips the approach axis. The mirrored gripper equals the original one
    reflected in its own finger axis (the two fingers swap places; the gripper is
    symmetric under that swap), so for a mirror the second column is negated:
    R' = T R diag(1, -1, 1), a proper rotation with approach axis T c3 and the same finger
    contact points. Widths are unchanged.
    """
    T = T.to(action)
    out = action.clone()
    out[:, POS] = (T @ action[:, POS, None])[..., 0]
    out[:, COL1] = (T @ action[:, COL1, None])[..., 0]
    sign = torch.where(mirrored.to(action.device), -1.0, 1.0).to(action)[:, None]
    out[:, COL2] = sign * (T @ action[:, COL2, None])[..., 0]
    return out


def rotation_from_action(action: np.ndarray | torch.Tensor):
    """(...,11) -> (...,3,3) TCP rotation [c1, c2, c1 x c2] (columns)."""
    lib = torch if isinstance(action, torch.Tensor) else np
    c1, c2 = action[..., COL1], action[..., COL2]
    c3 = torch.linalg.cross(c1, c2) if lib is torch else np.cross(c1, c2)
    return lib.stack([c1, c2, c3], -1)


def gripper_points(action: np.ndarray, gripper: Gripper, n: int = 8) -> np.ndarray:
    """Points on both fingers' inner contact lines (x = 0, y = ±w/2 in the TCP frame) from
    the fingers' upper end to their tips (gripper.z_top .. z_tip along TCP z), at the width
    before and the closed width: (4n, 3), base frame. Used by tests (equivariance of the
    action transform) and by the plots (drawing the fingers)."""
    return finger_lines(np.asarray(action, np.float64), gripper, n)


# ------------------------------------------------------------------- tensors for training


@dataclass
class TrainingData:
    """Normalised clouds and actions of every state as tensors on one device, the
    transition/state index sets of each split, and (optionally) each encoder's
    neighbourhood indices computed once per state."""

    points: torch.Tensor          # (S, N, 3) normalised
    actions: torch.Tensor         # (S, 11) normalised, zeros where there is no action
    normaliser: Normaliser
    cloud: str
    transitions: dict[str, torch.Tensor]
    states: dict[str, torch.Tensor]
    neighbourhoods: dict[str, torch.Tensor] = field(default_factory=dict)

    @classmethod
    def build(cls, ds: PublishedDataset, cloud: str, normaliser: Normaliser, device: torch.device,
              ae_states: str = "inputs", val_fraction: float = 0.0, val_seed: int = 0) -> "TrainingData":
        """Splits 'train', 'val' (validation episodes drawn from the training episodes,
        see validation_episodes) and 'test'. ae_states: the autoencoder's states, the
        inputs of transitions ('inputs', the thesis) or every state ('all')."""
        if ae_states not in ("inputs", "all"):
            raise DatasetError(f"ae_states {ae_states!r}: choose inputs or all")
        pts = torch.from_numpy(normaliser.points(ds.clouds(cloud).astype(np.float32))).float()
        act = np.nan_to_num(normaliser.action(ds.action.astype(np.float32)), nan=0.0)
        rows = row_splits(ds, val_fraction, val_seed)
        keep = ds.has_action if ae_states == "inputs" else np.ones(ds.n_states, bool)
        return cls(
            points=pts.to(device), actions=torch.from_numpy(act).float().to(device),
            normaliser=normaliser, cloud=cloud,
            transitions={s: torch.from_numpy(np.flatnonzero(ds.has_action & (rows == s))).to(device) for s in SPLITS},
            states={s: torch.from_numpy(np.flatnonzero(keep & (rows == s))).to(device) for s in SPLITS})

    @torch.no_grad()
    def cache_neighbourhoods(self, encoder, chunk: int = 16) -> None:
        """Run encoder.neighbourhoods once per state and keep the indices (int16/int32)."""
        parts: dict[str, list[torch.Tensor]] = {}
        for a in range(0, len(self.points), chunk):
            for k, v in (encoder.neighbourhoods(self.points[a:a + chunk]) or {}).items():
                parts.setdefault(k, []).append(v.to(torch.int16 if self.points.shape[1] < 2 ** 15 else torch.int32))
        self.neighbourhoods = {k: torch.cat(v) for k, v in parts.items()}

    def neighbourhoods_of(self, rows: torch.Tensor) -> dict[str, torch.Tensor] | None:
        if not self.neighbourhoods:
            return None
        return {k: v[rows].long() for k, v in self.neighbourhoods.items()}

    def eval_split(self, kind: str, prefer: str = "test") -> str:
        """`prefer` ('test' or 'val') when that split has any rows, else 'train' (tiny datasets)."""
        table = self.transitions if kind == "transitions" else self.states
        return prefer if len(table[prefer]) else "train"
