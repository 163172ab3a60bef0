"""The episode store: demonstrations in one zarr group, in Diffusion Policy's replay-buffer shape.

Layout on disk (schema version 2, see docs/interfaces.md and DESIGN.md)::

    <path>/                      zarr group, attributes below
      data/action      (N, D)       float32  canonical ActionLayout channels, absolute targets
                                             in the odometry frame
      data/ee_left     (N, 4, 4)    float32  EE poses in the base frame
      data/ee_right    (N, 4, 4)    float32
      data/gripper     (N, g)       float32
      data/base_pose   (N, 4, 4)    float32  base pose in the odometry frame
      data/joint_pos   (N, n)       float32
      data/objects/<name> (N, 4, 4) float32  pose of task object <name> in the base frame of
                                             the same step (like ee_left): ᵇT_obj = (ᵒT_b)⁻¹ ᵒT_obj
      data/images/<camera> (N, H, W, 3) uint8, chunked per frame
      meta/episode_ends (E,)        int64    cumulative episode lengths

All episodes are concatenated along time; episode i covers rows
``[episode_ends[i-1], episode_ends[i])`` (with ``episode_ends[-1] := 0``).

Attributes: ``schema_version``, ``layout`` (name + channel names), ``action_dim``,
``action_dt``, ``cameras``, ``image_size``, ``objects`` (the object names, in order),
``robot_model``, ``task``, ``episode_seeds``, ``episode_success``.

Versions: 1 had no object poses; 2 adds ``data/objects/<name>`` and the ``objects`` attribute. A
store of another version is refused with a message naming both versions (regenerate it with
``mof demos``).

Every episode is validated completely before anything is written, so a bad episode raises a
``ValueError`` naming the offending key and leaves the store unchanged.

Crash safety: an episode is committed by its entry in ``meta/episode_ends``, written last (data
rows first, then the seed/success attributes, then the end). Each zarr file is replaced
atomically, so a process that dies mid-append leaves at most rows (and attribute entries) past
the last committed episode, or a trailing end still at the fill value 0. Opening compares the
row counts with ``episode_ends``: uncommitted rows are ignored with a warning (mode ``"r"``) or
dropped with a warning (mode ``"a"``); fewer rows than committed is damage and is refused.
"""

from __future__ import annotations

import shutil
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeAlias, cast

import numpy as np
import zarr

from mof_core.rigid import rotation_defect

#: a zarr array of any metadata version (zarr 3's Array is generic in it)
ZarrArray: TypeAlias = "zarr.Array[Any]"

SCHEMA_VERSION = 2
#: what each schema version added (for the refusal message of an older store).
SCHEMA_CHANGES: dict[int, str] = {2: "object poses data/objects/<name> (N, 4, 4) in the base frame of each step"}

#: Low-dimensional keys every episode carries, with their trailing shapes (None: free, fixed by
#: the first episode).
POSE_KEYS: tuple[str, ...] = ("ee_left", "ee_right", "base_pose")
LOWDIM_KEYS: tuple[str, ...] = ("action", "ee_left", "ee_right", "gripper", "base_pose", "joint_pos")
IMAGE_PREFIX = "images/"
OBJECT_PREFIX = "objects/"

#: Rows per chunk of the low-dimensional arrays (images are chunked per frame).
_LOWDIM_CHUNK_ROWS = 4096
#: Tolerance of the SE(3) check on poses written to the store (float32 data from a simulator).
_SE3_TOL = 1e-3


def layout_channel_names(layout: Any) -> tuple[str, ...]:
    """The channel names of an ``ActionLayout`` (the identity of a layout in a store)."""
    names = getattr(layout, "channel_names", None)
    if callable(names):
        names = names()
    if names is None:
        raise TypeError(f"layout {layout!r} has no channel_names")
    return tuple(str(n) for n in names)


def _layout_name(layout: Any) -> str:
    name = getattr(layout, "name", None)
    return str(name) if name is not None else type(layout).__name__


def known_layouts() -> list[Any]:
    """The action layouts this code knows (a store with any other layout is refused)."""
    from mof_core.action_space import ActionLayout

    layouts = [ActionLayout.bimanual(gripper_dim=1), ActionLayout.bimanual(gripper_dim=6)]
    real = getattr(ActionLayout, "real", None)
    if real is not None:
        layouts.append(real())
    return layouts


def layout_from_channel_names(names: Sequence[str]) -> Any:
    """The known ``ActionLayout`` with exactly these channel names; ValueError naming them otherwise."""
    names = tuple(names)
    for layout in known_layouts():
        if layout_channel_names(layout) == names:
            return layout
    raise ValueError(
        f"unknown action layout: channel names {list(names)} match none of the known layouts "
        f"(ActionLayout.bimanual(gripper_dim=1|6), ActionLayout.real())"
    )


def _check_se3(name: str, poses: np.ndarray) -> None:
    """Raise ValueError unless every (4, 4) matrix is a rigid transform (R^T R = I, det R = 1)."""
    bottom = poses[:, 3, :]
    if not np.allclose(bottom, np.array([0.0, 0.0, 0.0, 1.0]), atol=_SE3_TOL):
        raise ValueError(f"episode key {name!r}: last row of a pose is not [0, 0, 0, 1]")
    ortho, det_min = rotation_defect(poses[:, :3, :3])
    if ortho > _SE3_TOL:
        raise ValueError(f"episode key {name!r}: rotation part is not orthonormal (max |R^T R - I| = {ortho:.3g})")
    if det_min < 0.0:
        raise ValueError(f"episode key {name!r}: rotation part has determinant -1 (a reflection)")


class EpisodeStore:
    """Demonstrations in a zarr group (schema version 2). Use ``create`` or ``open``."""

    def __init__(self, group: zarr.Group, path: Path, writable: bool) -> None:
        self._group = group
        self.path = path
        self.writable = writable
        self._layout: Any | None = None
        self._validate_attrs()
        self._n_episodes = self._committed_episodes()

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(
        cls,
        path: str | Path,
        layout: Any,
        cameras: Sequence[str] = ("head", "left_wrist", "right_wrist"),
        image_size: tuple[int, int] = (84, 84),
        action_dt: float = 0.2,
        robot_model: str = "rby1a",
        task: str = "",
        overwrite: bool = False,
        objects: Sequence[str] = (),
    ) -> EpisodeStore:
        """A new, empty store at ``path``.

        ``cameras=()`` gives a low-dimensional store (no images). ``objects`` names the task
        objects whose poses every episode carries as ``objects/<name>`` (base frame of each
        step). An existing path is refused unless ``overwrite=True`` (then it is deleted first).
        """
        path = Path(path)
        names = layout_channel_names(layout)
        cameras = tuple(str(c) for c in cameras)
        if len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras must be distinct, got {list(cameras)}")
        for cam in cameras:
            if not cam or "/" in cam:
                raise ValueError(f"camera name {cam!r} must be non-empty and contain no '/'")
        objects = tuple(str(o) for o in objects)
        if len(set(objects)) != len(objects):
            raise ValueError(f"objects must be distinct, got {list(objects)}")
        for name in objects:
            if not name or "/" in name:
                raise ValueError(f"object name {name!r} must be non-empty and contain no '/'")
        if len(image_size) != 2 or min(int(s) for s in image_size) <= 0:
            raise ValueError(f"image_size must be (H, W) with positive sizes, got {image_size}")
        if not np.isfinite(action_dt) or action_dt <= 0:
            raise ValueError(f"action_dt must be a positive number of seconds, got {action_dt}")
        if path.exists():
            if not overwrite:
                raise FileExistsError(f"episode store {path} already exists (pass overwrite=True to replace it)")
            shutil.rmtree(path)
        group = zarr.open_group(str(path), mode="w")
        group.require_group("data")
        meta = group.require_group("meta")
        meta.create_array("episode_ends", shape=(0,), dtype="int64", chunks=(4096,))
        group.attrs.update(
            {
                "schema_version": SCHEMA_VERSION,
                "layout": {"name": _layout_name(layout), "channel_names": list(names)},
                "action_dim": len(names),
                "action_dt": float(action_dt),
                "cameras": list(cameras),
                "image_size": [int(image_size[0]), int(image_size[1])],
                "objects": list(objects),
                "robot_model": str(robot_model),
                "task": str(task),
                "episode_seeds": [],
                "episode_success": [],
            }
        )
        store = cls(group, path, writable=True)
        store._layout = layout
        return store

    @classmethod
    def open(cls, path: str | Path, mode: str = "r") -> EpisodeStore:
        """Open an existing store (``mode="r"`` read-only, ``"a"`` to append episodes).

        Refuses (ValueError) a store whose schema version or action layout is unknown, naming it.
        """
        path = Path(path)
        if mode not in ("r", "a"):
            raise ValueError(f"mode must be 'r' or 'a', got {mode!r}")
        if not path.exists():
            raise FileNotFoundError(f"episode store {path} does not exist")
        try:
            group = zarr.open_group(str(path), mode="r" if mode == "r" else "r+")
        except Exception as exc:  # zarr raises several types for a directory that is no group
            raise ValueError(f"{path} is not a zarr episode store ({exc})") from exc
        store = cls(group, path, writable=(mode == "a"))
        store._layout = layout_from_channel_names(store.attrs["layout"]["channel_names"])
        return store

    def _validate_attrs(self) -> None:
        attrs = dict(self._group.attrs)
        version = attrs.get("schema_version")
        if version != SCHEMA_VERSION:
            if isinstance(version, int) and not isinstance(version, bool) and version < SCHEMA_VERSION:
                added = "; ".join(f"version {v} adds {SCHEMA_CHANGES[v]}" for v in range(version + 1, SCHEMA_VERSION + 1)
                                  if v in SCHEMA_CHANGES)
                raise ValueError(
                    f"episode store {self.path} has schema version {version}, this code reads version {SCHEMA_VERSION} "
                    f"({added}): regenerate it with `mof demos`"
                )
            raise ValueError(
                f"episode store {self.path}: unknown schema version {version!r} (this code reads version {SCHEMA_VERSION})"
            )
        for key in ("layout", "action_dim", "action_dt", "cameras", "image_size", "objects", "episode_seeds",
                    "episode_success"):
            if key not in attrs:
                raise ValueError(f"episode store {self.path}: attribute {key!r} is missing")
        if "meta/episode_ends" not in self._group:
            raise ValueError(f"episode store {self.path}: meta/episode_ends is missing")

    def _committed_episodes(self) -> int:
        """Episodes whose ``episode_ends`` entry was written; warns about (mode "a": drops) the rest.

        The committed prefix of ``episode_ends`` is strictly increasing and positive (a torn
        append leaves one trailing 0). Every data array must hold at least ``ends[n-1]`` rows;
        rows past it, attribute entries past ``n`` and a torn trailing end are uncommitted.
        """
        ends_array = cast("ZarrArray", self._group["meta/episode_ends"])
        ends = np.asarray(ends_array[:], dtype=np.int64)
        n = 0
        while n < ends.shape[0] and ends[n] > (ends[n - 1] if n else 0):
            n += 1
        if n < ends.shape[0] - 1:
            raise ValueError(f"episode store {self.path}: meta/episode_ends is not increasing at episode {n} "
                             f"({ends[: n + 2].tolist()}...): the store is damaged")
        steps = int(ends[n - 1]) if n else 0
        data = cast(zarr.Group, self._group["data"])
        present = [k for k in self.keys if k in data]
        if n and len(present) < len(self.keys):
            missing = sorted(set(self.keys) - set(present))
            raise ValueError(f"episode store {self.path}: arrays {missing} are missing but episode_ends commits "
                             f"{steps} rows: the store is damaged")
        extra = 0
        for key in present:
            rows = int(cast("ZarrArray", data[key]).shape[0])
            if rows < steps:
                raise ValueError(f"episode store {self.path}: data/{key} has {rows} rows but episode_ends commits "
                                 f"{steps}: the store is damaged")
            extra = max(extra, rows - steps)
        attrs: dict[str, Any] = dict(self._group.attrs)
        for key in ("episode_seeds", "episode_success"):
            if len(attrs[key]) < n:
                raise ValueError(f"episode store {self.path}: attribute {key!r} has {len(attrs[key])} entries for "
                                 f"{n} committed episodes: the store is damaged")
        if extra == 0 and n == ends.shape[0] and all(len(attrs[k]) == n for k in ("episode_seeds", "episode_success")):
            return n
        what = f"{extra} uncommitted rows after episode {n - 1} (an append that did not finish)"
        if not self.writable:
            warnings.warn(f"episode store {self.path}: {what} are ignored; opening it with mode='a' drops them",
                          stacklevel=4)
            return n
        warnings.warn(f"episode store {self.path}: dropping {what}", stacklevel=4)
        for key in present:
            array = cast("ZarrArray", data[key])
            array.resize((steps, *array.shape[1:]))
        self._group.attrs.update({k: list(attrs[k])[:n] for k in ("episode_seeds", "episode_success")})
        ends_array.resize((n,))
        return n

    # ------------------------------------------------------------------ properties
    @property
    def attrs(self) -> dict[str, Any]:
        """The store's attributes (a copy; see the module docstring for the keys)."""
        return dict(self._group.attrs)

    @property
    def layout(self) -> Any:
        """The ``ActionLayout`` of ``data/action``."""
        return self._layout

    @property
    def channel_names(self) -> tuple[str, ...]:
        return tuple(self.attrs["layout"]["channel_names"])

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.attrs["cameras"])

    @property
    def objects(self) -> tuple[str, ...]:
        """Names of the task objects whose poses the store holds (``objects/<name>``)."""
        return tuple(self.attrs["objects"])

    @property
    def action_dt(self) -> float:
        return float(self.attrs["action_dt"])

    @property
    def episode_ends(self) -> np.ndarray:
        """Cumulative episode lengths, (E,) int64 (committed episodes only)."""
        return np.asarray(cast("ZarrArray", self._group["meta/episode_ends"])[: self._n_episodes], dtype=np.int64)

    @property
    def n_episodes(self) -> int:
        return self._n_episodes

    @property
    def n_steps(self) -> int:
        ends = cast("ZarrArray", self._group["meta/episode_ends"])
        return int(cast(np.int64, ends[self._n_episodes - 1])) if self._n_episodes else 0

    @property
    def episode_seeds(self) -> list[int]:
        return list(self.attrs["episode_seeds"])[: self._n_episodes]

    @property
    def episode_success(self) -> list[bool]:
        return list(self.attrs["episode_success"])[: self._n_episodes]

    @property
    def keys(self) -> tuple[str, ...]:
        """The data keys of every episode: the low-dim keys, ``objects/<name>``, then ``images/<camera>``."""
        return LOWDIM_KEYS + tuple(OBJECT_PREFIX + o for o in self.objects) + tuple(IMAGE_PREFIX + c for c in self.cameras)

    def episode_slice(self, i: int) -> slice:
        """Rows of episode ``i`` in every ``data/`` array."""
        n = self.n_episodes
        if not -n <= i < n:
            raise IndexError(f"episode index {i} out of range for a store with {n} episodes")
        i = i % n
        ends = cast("ZarrArray", self._group["meta/episode_ends"])
        start = int(cast(np.int64, ends[i - 1])) if i > 0 else 0
        return slice(start, int(cast(np.int64, ends[i])))

    def array(self, key: str) -> ZarrArray:
        """The zarr array ``data/<key>`` (index it to read; ``[:]`` loads it)."""
        if key not in self.keys:
            raise KeyError(f"no array {key!r} in the store; keys are {list(self.keys)}")
        full = f"data/{key}"
        if full not in self._group:
            raise KeyError(f"array {key!r} is not written yet (the store has no episodes)")
        return cast("ZarrArray", self._group[full])

    def episode(self, i: int, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Episode ``i`` as numpy arrays (all keys, or the given ones)."""
        sl = self.episode_slice(i)
        return {k: np.asarray(self.array(k)[sl]) for k in (keys if keys is not None else self.keys)}

    # ------------------------------------------------------------------ writing
    def _validate_episode(self, episode: Mapping[str, Any]) -> dict[str, np.ndarray]:
        expected = set(self.keys)
        given = set(episode)
        if given - expected:
            raise ValueError(f"episode has unknown keys {sorted(given - expected)}; the store's keys are {list(self.keys)}")
        if expected - given:
            raise ValueError(f"episode is missing keys {sorted(expected - given)}")
        out: dict[str, np.ndarray] = {}
        length: int | None = None
        for key in self.keys:
            value = np.asarray(episode[key])
            if value.ndim == 0:
                raise ValueError(f"episode key {key!r} is a scalar, expected an array with a time axis")
            if length is None:
                length = int(value.shape[0])
                if length == 0:
                    raise ValueError(f"episode key {key!r} has zero time steps")
            elif value.shape[0] != length:
                raise ValueError(f"episode key {key!r} has {value.shape[0]} time steps, {LOWDIM_KEYS[0]!r} has {length}")
            if key.startswith(IMAGE_PREFIX):
                h, w = self.attrs["image_size"]
                if value.dtype != np.uint8:
                    raise ValueError(f"episode key {key!r} must be uint8 RGB, got dtype {value.dtype}")
                if value.shape[1:] != (h, w, 3):
                    raise ValueError(f"episode key {key!r} has shape {value.shape}, expected (T, {h}, {w}, 3)")
                out[key] = value
                continue
            if not np.issubdtype(value.dtype, np.number) or np.issubdtype(value.dtype, np.complexfloating):
                raise ValueError(f"episode key {key!r} must be real numbers, got dtype {value.dtype}")
            value = value.astype(np.float32)
            if not np.all(np.isfinite(value)):
                raise ValueError(f"episode key {key!r} contains NaN or inf")
            if key == "action":
                if value.shape[1:] != (self.attrs["action_dim"],):
                    raise ValueError(
                        f"episode key 'action' has shape {value.shape}, expected (T, {self.attrs['action_dim']}) for the store's layout"
                    )
            elif key in POSE_KEYS or key.startswith(OBJECT_PREFIX):
                if value.shape[1:] != (4, 4):
                    raise ValueError(f"episode key {key!r} has shape {value.shape}, expected (T, 4, 4)")
                _check_se3(key, value)
            elif value.ndim != 2:
                raise ValueError(f"episode key {key!r} has shape {value.shape}, expected (T, n)")
            full = f"data/{key}"
            if full in self._group and cast("ZarrArray", self._group[full]).shape[1:] != value.shape[1:]:
                raise ValueError(
                    f"episode key {key!r} has per-step shape {value.shape[1:]}, the store holds {cast('ZarrArray', self._group[full]).shape[1:]}"
                )
            out[key] = value
        return out

    def add_episode(self, episode: Mapping[str, Any], seed: int | None = None, success: bool = True) -> int:
        """Validate and append one episode; returns its index.

        ``episode`` maps every key of ``self.keys`` to an array with the same number of time
        steps T. A ValueError names the first bad key; the store is left unchanged then.
        """
        if not self.writable:
            raise PermissionError(f"episode store {self.path} is open read-only (open it with mode='a')")
        arrays = self._validate_episode(episode)
        data = cast(zarr.Group, self._group["data"])
        for key, value in arrays.items():
            if key not in data:
                chunk_rows = 1 if key.startswith(IMAGE_PREFIX) else _LOWDIM_CHUNK_ROWS
                data.create_array(
                    key, shape=(0, *value.shape[1:]), dtype=value.dtype, chunks=(chunk_rows, *value.shape[1:])
                )
            cast("ZarrArray", data[key]).append(value, axis=0)
        length = next(iter(arrays.values())).shape[0]
        seeds = [*self.episode_seeds, None if seed is None else int(seed)]
        flags = [*self.episode_success, bool(success)]
        self._group.attrs.update({"episode_seeds": seeds, "episode_success": flags})
        # the commit: an episode exists once its end is written (see the module docstring)
        ends = cast("ZarrArray", self._group["meta/episode_ends"])
        ends.append(np.array([self.n_steps + length], dtype=np.int64))
        self._n_episodes += 1
        return self._n_episodes - 1

    def __repr__(self) -> str:
        return (
            f"EpisodeStore({str(self.path)!r}, episodes={self.n_episodes}, steps={self.n_steps}, "
            f"cameras={list(self.cameras)}, task={self.attrs.get('task')!r})"
        )
