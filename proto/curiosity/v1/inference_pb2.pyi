from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class EmbedRequest(_message.Message):
    __slots__ = ("images", "normalize")
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    NORMALIZE_FIELD_NUMBER: _ClassVar[int]
    images: _containers.RepeatedScalarFieldContainer[bytes]
    normalize: bool
    def __init__(self, images: _Optional[_Iterable[bytes]] = ..., normalize: _Optional[bool] = ...) -> None: ...

class Embedding(_message.Message):
    __slots__ = ("values",)
    VALUES_FIELD_NUMBER: _ClassVar[int]
    values: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, values: _Optional[_Iterable[float]] = ...) -> None: ...

class EmbedResponse(_message.Message):
    __slots__ = ("model_id", "dim", "embeddings")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    DIM_FIELD_NUMBER: _ClassVar[int]
    EMBEDDINGS_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    dim: int
    embeddings: _containers.RepeatedCompositeFieldContainer[Embedding]
    def __init__(self, model_id: _Optional[str] = ..., dim: _Optional[int] = ..., embeddings: _Optional[_Iterable[_Union[Embedding, _Mapping]]] = ...) -> None: ...

class RetrieveRequest(_message.Message):
    __slots__ = ("image", "embedding", "k", "exclude_self", "exclude_interaction_id", "min_score", "filter")
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    EMBEDDING_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    EXCLUDE_SELF_FIELD_NUMBER: _ClassVar[int]
    EXCLUDE_INTERACTION_ID_FIELD_NUMBER: _ClassVar[int]
    MIN_SCORE_FIELD_NUMBER: _ClassVar[int]
    FILTER_FIELD_NUMBER: _ClassVar[int]
    image: bytes
    embedding: Embedding
    k: int
    exclude_self: bool
    exclude_interaction_id: str
    min_score: float
    filter: RetrieveFilter
    def __init__(self, image: _Optional[bytes] = ..., embedding: _Optional[_Union[Embedding, _Mapping]] = ..., k: _Optional[int] = ..., exclude_self: _Optional[bool] = ..., exclude_interaction_id: _Optional[str] = ..., min_score: _Optional[float] = ..., filter: _Optional[_Union[RetrieveFilter, _Mapping]] = ...) -> None: ...

class RetrieveFilter(_message.Message):
    __slots__ = ("object_id", "kind", "robot_id", "split", "category")
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    SPLIT_FIELD_NUMBER: _ClassVar[int]
    CATEGORY_FIELD_NUMBER: _ClassVar[int]
    object_id: str
    kind: str
    robot_id: str
    split: str
    category: str
    def __init__(self, object_id: _Optional[str] = ..., kind: _Optional[str] = ..., robot_id: _Optional[str] = ..., split: _Optional[str] = ..., category: _Optional[str] = ...) -> None: ...

class Neighbor(_message.Message):
    __slots__ = ("interaction_id", "object_id", "sha256", "score", "kind", "robot_id", "split", "category")
    INTERACTION_ID_FIELD_NUMBER: _ClassVar[int]
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    SPLIT_FIELD_NUMBER: _ClassVar[int]
    CATEGORY_FIELD_NUMBER: _ClassVar[int]
    interaction_id: str
    object_id: str
    sha256: str
    score: float
    kind: str
    robot_id: str
    split: str
    category: str
    def __init__(self, interaction_id: _Optional[str] = ..., object_id: _Optional[str] = ..., sha256: _Optional[str] = ..., score: _Optional[float] = ..., kind: _Optional[str] = ..., robot_id: _Optional[str] = ..., split: _Optional[str] = ..., category: _Optional[str] = ...) -> None: ...

class RetrieveResponse(_message.Message):
    __slots__ = ("model_id", "neighbors")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    NEIGHBORS_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    neighbors: _containers.RepeatedCompositeFieldContainer[Neighbor]
    def __init__(self, model_id: _Optional[str] = ..., neighbors: _Optional[_Iterable[_Union[Neighbor, _Mapping]]] = ...) -> None: ...

class GraspMapRequest(_message.Message):
    __slots__ = ("image",)
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    image: bytes
    def __init__(self, image: _Optional[bytes] = ...) -> None: ...

class Grasp2D(_message.Message):
    __slots__ = ("u", "v", "theta_deg", "p")
    U_FIELD_NUMBER: _ClassVar[int]
    V_FIELD_NUMBER: _ClassVar[int]
    THETA_DEG_FIELD_NUMBER: _ClassVar[int]
    P_FIELD_NUMBER: _ClassVar[int]
    u: float
    v: float
    theta_deg: float
    p: float
    def __init__(self, u: _Optional[float] = ..., v: _Optional[float] = ..., theta_deg: _Optional[float] = ..., p: _Optional[float] = ...) -> None: ...

class GraspMapResponse(_message.Message):
    __slots__ = ("model_id", "angles_deg", "stride", "offset", "shape", "probabilities", "best", "top")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    ANGLES_DEG_FIELD_NUMBER: _ClassVar[int]
    STRIDE_FIELD_NUMBER: _ClassVar[int]
    OFFSET_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    PROBABILITIES_FIELD_NUMBER: _ClassVar[int]
    BEST_FIELD_NUMBER: _ClassVar[int]
    TOP_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    angles_deg: _containers.RepeatedScalarFieldContainer[float]
    stride: float
    offset: float
    shape: _containers.RepeatedScalarFieldContainer[int]
    probabilities: _containers.RepeatedScalarFieldContainer[float]
    best: Grasp2D
    top: _containers.RepeatedCompositeFieldContainer[Grasp2D]
    def __init__(self, model_id: _Optional[str] = ..., angles_deg: _Optional[_Iterable[float]] = ..., stride: _Optional[float] = ..., offset: _Optional[float] = ..., shape: _Optional[_Iterable[int]] = ..., probabilities: _Optional[_Iterable[float]] = ..., best: _Optional[_Union[Grasp2D, _Mapping]] = ..., top: _Optional[_Iterable[_Union[Grasp2D, _Mapping]]] = ...) -> None: ...
