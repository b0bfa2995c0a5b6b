"""se3et: SE(3)-equivariant registration of two partial point clouds, from Python.

A binding of the se3et Rust library (SE3ET, Lin, Zhu, Ghaffari, RA-L 2024, and the classical
FPFH + RANSAC + ICP pipeline). Clouds are (N, 3) numpy arrays (float32 or float64, any memory
layout), objects with a ``.points`` attribute (an Open3D ``PointCloud``; Open3D itself is not
needed) or paths to PLY, PCD, NPY, XYZ/TXT/CSV or KITTI ``.bin`` files.

    >>> import se3et
    >>> result = se3et.register("data/demo/ref.npy", "data/demo/src.npy")
    >>> result.ref_from_src            # 4x4 float64: p_ref = T @ [p_src, 1]

Computations release the GIL and run on a rayon thread pool (``set_num_threads``). Errors are
``Se3etError`` subclasses carrying the Rust error's message.
"""

from __future__ import annotations

import json
import os
import sys
import time
from typing import Any, Callable, Dict, List, Optional, Union

import numpy as np

from . import _se3et
from ._se3et import (
    ConfigError,
    FormatError,
    InvalidInputError,
    IoError,
    RegistrationFailed,
    RegistrationResult,
    Se3etError,
    WeightsError,
    get_num_threads,
    set_num_threads,
)

__all__ = [
    "ConfigError",
    "FormatError",
    "InvalidInputError",
    "IoError",
    "Model",
    "RegistrationFailed",
    "RegistrationResult",
    "Se3etError",
    "WeightsError",
    "default_options",
    "evaluate",
    "get_num_threads",
    "models",
    "read_cloud",
    "read_pairs",
    "refine",
    "register",
    "register_sequence",
    "SequenceMap",
    "rre_rte",
    "set_num_threads",
    "voxel_downsample",
    "write_cloud",
]

__version__ = "0.1.0"

CloudLike = Union[np.ndarray, "os.PathLike[str]", str, Any]
Progress = Union[None, bool, Callable[[int, int], Any]]


def _progress(progress: Progress, total: int, what: str) -> Callable[[int], None]:
    """A function of the number of items done: ``progress(done, total)`` when it is callable, a
    line on stderr with the time so far and an ETA when it is True (or None and stderr is a
    terminal), nothing otherwise."""
    if callable(progress):
        return lambda done: progress(done, total)
    if progress is None:
        progress = sys.stderr.isatty()
    if not progress or total == 0:
        return lambda done: None
    start = time.monotonic()

    def draw(done: int) -> None:
        elapsed = time.monotonic() - start
        eta = f"{elapsed / done * (total - done):.0f} s" if done else "?"
        sys.stderr.write(f"\r{what}: {done}/{total} pairs, {elapsed:.0f} s, ETA {eta}  ")
        if done == total:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return draw


def _cloud(cloud: CloudLike) -> Any:
    """A path (str or os.PathLike) as it is, anything else as a numpy array."""
    if isinstance(cloud, (str, os.PathLike)):
        return os.fspath(cloud)
    if hasattr(cloud, "points") and not isinstance(cloud, np.ndarray):
        cloud = cloud.points  # Open3D PointCloud: a Vector3dVector
    try:
        return np.asarray(cloud)
    except Exception as error:  # ragged lists and other non-arrays
        raise InvalidInputError(f"expected an (N, 3) array, an Open3D PointCloud or a path: {error}") from None


def _options(options: Dict[str, Any]) -> str:
    try:
        return json.dumps({k: (os.fspath(v) if isinstance(v, os.PathLike) else v) for k, v in options.items()})
    except TypeError as error:
        raise ConfigError(f"options must be JSON values (numbers, strings, booleans, dicts): {error}") from None


def _pair(ref: Optional[CloudLike], src: Optional[CloudLike], source: Optional[CloudLike], target: Optional[CloudLike]) -> "tuple[CloudLike, CloudLike]":
    """The (ref, src) clouds from se3et's names or Open3D's (``target`` is ref, ``source`` is src)."""
    if source is not None or target is not None:
        if ref is not None or src is not None:
            raise TypeError("give the clouds as ref/src or as target/source (Open3D's names), not both")
        if source is None or target is None:
            raise TypeError("source= and target= go together: source is moved onto target")
        return target, source
    if ref is None or src is None:
        raise TypeError("two clouds are needed: register(ref, src) or register(source=..., target=...)")
    return ref, src


def _guess(init: Any) -> Any:
    return None if init is None else np.asarray(init, dtype=np.float64)


def register(
    ref: Optional[CloudLike] = None,
    src: Optional[CloudLike] = None,
    method: str = "auto",
    *,
    source: Optional[CloudLike] = None,
    target: Optional[CloudLike] = None,
    init: Any = None,
    **options: Any,
) -> RegistrationResult:
    """Registers ``src`` onto ``ref``; the result's ``ref_from_src`` maps src points into the ref frame.

    **Argument order.** Positionally it is ``register(ref, src)``: the *reference* (Open3D's
    target) first. Open3D's ``registration_*`` functions take ``(source, target)``, the other
    way round; a positional call copied from Open3D returns the inverse transform. The keywords
    ``source=`` / ``target=`` take Open3D's names (``source`` is moved onto ``target``; the
    result maps source into target), so ``register(source=a, target=b)`` means what it does in
    Open3D.

    ``init``: a 4x4 guess of ``ref_from_src`` (Open3D's ``init``), for every method. It is
    refined by ICP and verified on the clouds like every other hypothesis; it is returned only
    when it verifies better than the method's answer (``result.hypotheses`` lists both), so a
    wrong guess does not spoil a right answer. ``refine`` runs ICP from a guess alone.

    ``method="auto"`` (default): both methods on the pair (the network loaded for this call;
    use ``Model`` and ``evaluate(model=...)`` for many pairs), every hypothesis of either and of a
    joint RANSAC verified on the clouds, the best one returned; ``result.hypotheses`` lists them
    with their source and score. Its options are the network's below, the fields of the Rust
    ``AutoConfig`` (``network_poses``, ``min_reliable_score``, ``verify={...}``, ...) and the FPFH
    options, flat; ``seed`` seeds both.

    ``method="fpfh"``: the classical pipeline; ``options`` are fields of the Rust
    ``FpfhPipelineConfig`` (``voxel_size`` in metres or ``"auto"``, ``seed``, ``icp_refine``, ``ransac={...}``, ...),
    unknown ones raise ``ConfigError``.

    ``method="se3et"``: the network, loaded for this call (use ``Model`` to load it once): the
    default shipped model (``models/se3et-i2-adapt3dm``, embedded; ``models()`` lists them) unless
    options name another: ``model`` (a shipped model's name), ``config`` (TOML path) with
    ``weights`` (safetensors path), ``weights`` alone (with the shipped model's config), or
    ``random_init=True`` with ``seed`` (random weights give meaningless estimates, flagged in
    ``warnings`` and ``reliable=False``); ``profile``.
    """
    ref, src = _pair(ref, src, source, target)
    return _se3et.register(_cloud(ref), _cloud(src), method, _options(options), _guess(init))


def refine(
    ref: Optional[CloudLike] = None,
    src: Optional[CloudLike] = None,
    init: Any = None,
    *,
    source: Optional[CloudLike] = None,
    target: Optional[CloudLike] = None,
    **options: Any,
) -> RegistrationResult:
    """Refines ``init``, a 4x4 guess of ``ref_from_src`` (identity when omitted), by
    point-to-plane ICP alone: Open3D's ``registration_icp``, with both clouds voxelised (the
    voxel chosen from the clouds unless ``voxel_size`` gives metres) and normals estimated, ICP
    at 1.5 then 0.4 voxels, and the plausibility checks behind ``reliable``. ICP converges to the
    nearest fit: the answer is as good as the guess. ``source=`` / ``target=`` as in
    ``register``; ``options`` are fields of the Rust ``RefineConfig`` (``voxel_size``,
    ``icp_distance_factors``, ``icp_max_iterations``, ...). The result's ``method`` is ``"icp"``.
    """
    ref, src = _pair(ref, src, source, target)
    guess = np.eye(4) if init is None else init
    return _se3et.refine(_cloud(ref), _cloud(src), _guess(guess), _options(options))


class SequenceMap:
    """What ``register_sequence`` returns.

    ``map_from_scan``: per scan, its 4x4 pose in the map (``p_map = T @ [p_scan, 1]``), or None
    for a scan that no kept pairwise answer joins to the others; ``placed``: which scans have a
    pose; ``anchor``: the scan whose frame the map is in; ``chained``: the poses that chaining
    the consecutive pairwise answers alone gives (scan 0's frame), to compare with; ``edges``:
    every registered pair (dicts with ``ref``, ``src``, ``kind`` ``"sequence"`` or ``"loop"``,
    ``ref_from_src``, ``reliable``, ``fitness``, ``weight`` in the pose graph, ``inlier``,
    ``residual_sigmas``, ``error``); ``map``: the merged, voxelised cloud, (M, 3) float32;
    ``voxel_size``: the pairwise voxel the settings are multiples of."""

    def __init__(self, record: Dict[str, Any], points: np.ndarray) -> None:
        pose = lambda rows: None if rows is None else np.asarray(rows, dtype=np.float64)
        self.anchor: int = record["anchor"]
        self.voxel_size: float = record["voxel_size"]
        self.map_from_scan: List[Optional[np.ndarray]] = [pose(p) for p in record["map_from_scan"]]
        self.chained: List[Optional[np.ndarray]] = [pose(p) for p in record["chained"]]
        self.edges: List[Dict[str, Any]] = record["edges"]
        self.map: np.ndarray = points

    @property
    def placed(self) -> List[bool]:
        """Per scan, whether it has a pose in the map."""
        return [p is not None for p in self.map_from_scan]

    def __repr__(self) -> str:
        kept = sum(e["inlier"] for e in self.edges)
        return (f"SequenceMap({sum(self.placed)}/{len(self.placed)} scans placed, "
                f"{kept}/{len(self.edges)} pairs kept, {len(self.map)} map points)")


def register_sequence(
    clouds: List[CloudLike],
    method: str = "auto",
    *,
    model: Optional["Model"] = None,
    map_options: Optional[Dict[str, Any]] = None,
    progress: Progress = None,
    **options: Any,
) -> SequenceMap:
    """Registers a sequence of scans into one map: each scan onto the ``window`` scans before it
    (default 2), then loop closures (pairs far apart in the sequence whose clouds, as placed so
    far, overlap), every pair as ``register(..., method, **options)`` does (seeded per pair
    from ``seed``), then one pose graph over the reliable answers that rejects those its loops
    contradict; the scans' poses and the merged cloud come back as a ``SequenceMap``.

    ``model``: a loaded ``Model`` for ``"se3et"`` / ``"auto"`` (otherwise the network is loaded
    once for the call). ``map_options``: fields of the Rust ``MapConfig`` (``window``,
    ``loop_closures``, ``loop_min_overlap``, ``loop_pairs_per_scan``, ``unreliable_weight``,
    ``rotation_sigma_deg``, ``translation_sigma_voxels``, ``outlier_sigmas``, ``map_voxels``);
    unknown ones raise ``ConfigError``. ``progress``: a callable given ``(done, total)`` after
    each pair (``total`` grows when the loop closures are known), or True for a line on stderr.
    """
    encoded_map = _options(map_options or {})
    # The Rust side reports (stage, done, total) per stage; the user's callback sees one count.
    current: Dict[str, Any] = {"stage": None, "total": 0, "finished": 0, "tick": None}

    def report(stage: str, done: int, total: int) -> None:
        if stage != current["stage"]:
            current["finished"] += current["total"]
            current.update(stage=stage, total=total)
            if not callable(progress):
                current["tick"] = _progress(progress, total, f"se3et.register_sequence ({stage})")
        if callable(progress):
            progress(current["finished"] + done, current["finished"] + total)
        else:
            current["tick"](done)

    record, points = _se3et.register_sequence(
        [_cloud(c) for c in clouds],
        method,
        _options(options),
        encoded_map,
        report,
        None if model is None else model._model,
    )
    return SequenceMap(json.loads(record), points)


def read_cloud(path: Union[str, "os.PathLike[str]"]) -> np.ndarray:
    """Reads a cloud file (format by extension) into an (N, 3) float32 array."""
    return _se3et.read_cloud(os.fspath(path))


def write_cloud(path: Union[str, "os.PathLike[str]"], points: CloudLike) -> None:
    """Writes (N, 3) points to a cloud file; the format comes from the extension."""
    _se3et.write_cloud(os.fspath(path), _cloud(points))


def voxel_downsample(points: CloudLike, voxel_size: float, mode: str = "nearest") -> np.ndarray:
    """Deterministic voxel-grid subsampling: ``mode="nearest"`` keeps the real point nearest each
    voxel's centroid (the SE3ET reference rule), ``"centroid"`` the centroid (Open3D's rule)."""
    return _se3et.voxel_downsample(_cloud(points), float(voxel_size), mode)


def read_pairs(pairs_csv: Union[str, "os.PathLike[str]"]) -> List[Dict[str, Any]]:
    """The pairs of a pairs CSV (``scene, ref_id, src_id, [benchmark], t00..t33``, as
    ``se3et eval --pairs`` reads it): dicts with ``scene``, ``ref_id``, ``src_id``,
    ``gt_ref_from_src`` (4x4 rows), ``overlap`` and ``benchmark``."""
    return json.loads(_se3et.read_pairs(os.fspath(pairs_csv)))


def evaluate(
    pairs_csv: Union[str, "os.PathLike[str]", List[Dict[str, Any]]],
    fragments: Union[str, "os.PathLike[str]"],
    method: Optional[str] = None,
    *,
    limit: Optional[int] = None,
    model: Optional["Model"] = None,
    progress: Progress = None,
    **options: Any,
) -> List[Dict[str, Any]]:
    """Registers every pair of a table (a pairs CSV path or ``read_pairs`` dicts) and scores it
    against its ground truth, sequentially, as trial 0 of ``se3et eval`` (same per-pair seeds,
    derived from ``seed``): one record per pair with ``est_ref_from_src``, ``rre_deg``,
    ``rte_m``, ``success`` (RRE < 15° and RTE < 0.3 m), ``reliable``, ``inlier_ratio_gt``,
    ``time_ms``, and ``error``/``error_type`` for a pair that failed (the others still run).

    Fragments are ``<fragments>/<scene>/cloud_bin_<id>.{npy,ply,pcd,pth}``. ``method`` defaults
    to ``"fpfh"``, or to ``"se3et"`` with ``model`` (a loaded ``Model``), with which ``"se3et"``
    and ``"auto"`` run without reloading the network per pair.

    ``progress``: a callable given ``(done, total)`` after each pair, or True for a progress line
    on stderr; by default the line is drawn when stderr is a terminal.
    """
    pairs = read_pairs(pairs_csv) if isinstance(pairs_csv, (str, os.PathLike)) else list(pairs_csv)
    if limit is not None:
        pairs = pairs[:limit]
    root = os.fspath(fragments)
    encoded = _options(options)
    name = method or ("fpfh" if model is None else "se3et")
    run = _se3et.evaluate_pair if model is None else model._model.evaluate_pair
    tick = _progress(progress, len(pairs), "se3et.evaluate")
    records = []
    for pair in pairs:
        records.append(json.loads(run(root, json.dumps(pair), name, encoded)))
        tick(len(records))
    return records


def default_options(method: str = "auto") -> Dict[str, Any]:
    """The options of ``method`` (``"auto"``, ``"fpfh"``, ``"se3et"`` or ``"refine"``) with their
    defaults, as ``register`` / ``refine`` take them (nested dicts such as ``ransac`` and
    ``verify`` included). Unknown options, nested ones too, raise ``ConfigError``."""
    return json.loads(_se3et.default_options(method))


def models() -> List[Dict[str, Any]]:
    """The shipped models, the default first: ``[{"name", "summary", "default"}]``; pass a name
    as ``Model(model=name)`` or the option ``model=name``."""
    return json.loads(_se3et.shipped_models())


def rre_rte(estimate: np.ndarray, gt: np.ndarray) -> "tuple[float, float]":
    """Relative rotation error (degrees) and translation error (metres) of a 4x4 estimate."""
    estimate, gt = np.asarray(estimate, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    cos = (np.trace(estimate[:3, :3].T @ gt[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))), float(np.linalg.norm(gt[:3, 3] - estimate[:3, 3]))


class Model:
    """The SE3ET network, loaded once: ``Model()`` is the default shipped model
    (``models/se3et-i2-adapt3dm``, embedded), ``Model(model="se3et-i2-synth")`` another shipped one
    (``models()`` lists them), ``Model(config, weights)`` a model from files, ``Model(weights=...)``
    other weights for the shipped model's config, ``Model(config, random_init=True, seed=1)``
    random weights (estimates are meaningless, and each result says so in ``warnings``)."""

    def __init__(
        self,
        config: Optional[Union[str, "os.PathLike[str]"]] = None,
        weights: Optional[Union[str, "os.PathLike[str]"]] = None,
        *,
        model: Optional[str] = None,
        random_init: bool = False,
        seed: int = 0,
    ) -> None:
        self._model = _se3et.Model(
            None if config is None else os.fspath(config),
            None if weights is None else os.fspath(weights),
            model=model,
            random_init=random_init,
            seed=seed,
        )

    @property
    def random_init(self) -> bool:
        """Whether the weights are random."""
        return self._model.random_init

    def register(
        self,
        ref: Optional[CloudLike] = None,
        src: Optional[CloudLike] = None,
        method: str = "se3et",
        *,
        source: Optional[CloudLike] = None,
        target: Optional[CloudLike] = None,
        init: Any = None,
        **options: Any,
    ) -> RegistrationResult:
        """Registers ``src`` onto ``ref`` with this model: ``method="se3et"`` (as
        ``register(..., method="se3et")``) or ``"auto"`` (as ``register(..., method="auto")``
        with this network; ``options`` are auto's). ``source=``/``target=`` and ``init`` as in
        ``register``."""
        ref, src = _pair(ref, src, source, target)
        return self._model.register(_cloud(ref), _cloud(src), method, _options(options), _guess(init))

    def features(self, cloud: CloudLike) -> Dict[str, np.ndarray]:
        """The backbone features of one cloud, voxelised at the model's input voxel size:
        ``points_f`` (N_f, 3) and invariant ``feats_f`` (N_f, D_f) at the fine stage,
        ``points_c`` (N_c, 3) and ``feats_c`` (N_c, D_c, the equivariant superpoint features'
        maximum over anchors)."""
        return self._model.features(_cloud(cloud))
