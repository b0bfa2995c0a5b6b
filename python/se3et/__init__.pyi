"""Type stubs of the se3et package."""

import os
from typing import Any, Callable, Dict, List, Optional, Tuple, Union

import numpy as np
import numpy.typing as npt

from ._se3et import (
    ConfigError as ConfigError,
    FormatError as FormatError,
    InvalidInputError as InvalidInputError,
    IoError as IoError,
    RegistrationFailed as RegistrationFailed,
    RegistrationResult as RegistrationResult,
    Se3etError as Se3etError,
    WeightsError as WeightsError,
    get_num_threads as get_num_threads,
    set_num_threads as set_num_threads,
)

__version__: str
PathLike = Union[str, "os.PathLike[str]"]
CloudLike = Union[npt.ArrayLike, PathLike, Any]

def register(
    ref: Optional[CloudLike] = None,
    src: Optional[CloudLike] = None,
    method: str = "auto",
    *,
    source: Optional[CloudLike] = None,
    target: Optional[CloudLike] = None,
    init: Optional[npt.ArrayLike] = None,
    **options: Any,
) -> RegistrationResult: ...
def refine(
    ref: Optional[CloudLike] = None,
    src: Optional[CloudLike] = None,
    init: Optional[npt.ArrayLike] = None,
    *,
    source: Optional[CloudLike] = None,
    target: Optional[CloudLike] = None,
    **options: Any,
) -> RegistrationResult: ...
class SequenceMap:
    anchor: int
    voxel_size: float
    map_from_scan: List[Optional[npt.NDArray[np.float64]]]
    chained: List[Optional[npt.NDArray[np.float64]]]
    edges: List[Dict[str, Any]]
    map: npt.NDArray[np.float32]
    @property
    def placed(self) -> List[bool]: ...

def register_sequence(
    clouds: List[CloudLike],
    method: str = "auto",
    *,
    model: Optional["Model"] = None,
    map_options: Optional[Dict[str, Any]] = None,
    progress: Union[None, bool, Callable[[int, int], Any]] = None,
    **options: Any,
) -> SequenceMap: ...
def default_options(method: str = "auto") -> Dict[str, Any]: ...
def read_cloud(path: PathLike) -> npt.NDArray[np.float32]: ...
def write_cloud(path: PathLike, points: CloudLike) -> None: ...
def voxel_downsample(points: CloudLike, voxel_size: float, mode: str = "nearest") -> npt.NDArray[np.float32]: ...
def read_pairs(pairs_csv: PathLike) -> List[Dict[str, Any]]: ...
def evaluate(
    pairs_csv: Union[PathLike, List[Dict[str, Any]]],
    fragments: PathLike,
    method: Optional[str] = None,
    *,
    limit: Optional[int] = None,
    model: Optional[Model] = None,
    progress: Union[None, bool, Callable[[int, int], Any]] = None,
    **options: Any,
) -> List[Dict[str, Any]]: ...
def rre_rte(estimate: npt.ArrayLike, gt: npt.ArrayLike) -> Tuple[float, float]: ...
def models() -> List[Dict[str, Any]]: ...

class Model:
    def __init__(self, config: Optional[PathLike] = None, weights: Optional[PathLike] = None, *, model: Optional[str] = None, random_init: bool = False, seed: int = 0) -> None: ...
    @property
    def random_init(self) -> bool: ...
    def register(
        self,
        ref: Optional[CloudLike] = None,
        src: Optional[CloudLike] = None,
        method: str = "se3et",
        *,
        source: Optional[CloudLike] = None,
        target: Optional[CloudLike] = None,
        init: Optional[npt.ArrayLike] = None,
        **options: Any,
    ) -> RegistrationResult: ...
    def features(self, cloud: CloudLike) -> Dict[str, npt.NDArray[np.float32]]: ...
