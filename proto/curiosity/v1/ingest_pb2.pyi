import datetime

from google.protobuf import timestamp_pb2 as _timestamp_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Image(_message.Message):
    __slots__ = ("role", "data")
    ROLE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    role: str
    data: bytes
    def __init__(self, role: _Optional[str] = ..., data: _Optional[bytes] = ...) -> None: ...

class Grasp(_message.Message):
    __slots__ = ("u", "v", "theta_deg", "success")
    U_FIELD_NUMBER: _ClassVar[int]
    V_FIELD_NUMBER: _ClassVar[int]
    THETA_DEG_FIELD_NUMBER: _ClassVar[int]
    SUCCESS_FIELD_NUMBER: _ClassVar[int]
    u: float
    v: float
    theta_deg: float
    success: bool
    def __init__(self, u: _Optional[float] = ..., v: _Optional[float] = ..., theta_deg: _Optional[float] = ..., success: _Optional[bool] = ...) -> None: ...

class Push(_message.Message):
    __slots__ = ("x_start", "y_start", "x_final", "y_final", "z_height")
    X_START_FIELD_NUMBER: _ClassVar[int]
    Y_START_FIELD_NUMBER: _ClassVar[int]
    X_FINAL_FIELD_NUMBER: _ClassVar[int]
    Y_FINAL_FIELD_NUMBER: _ClassVar[int]
    Z_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    x_start: float
    y_start: float
    x_final: float
    y_final: float
    z_height: float
    def __init__(self, x_start: _Optional[float] = ..., y_start: _Optional[float] = ..., x_final: _Optional[float] = ..., y_final: _Optional[float] = ..., z_height: _Optional[float] = ...) -> None: ...

class PokePoint(_message.Message):
    __slots__ = ("t", "reading")
    T_FIELD_NUMBER: _ClassVar[int]
    READING_FIELD_NUMBER: _ClassVar[int]
    t: float
    reading: float
    def __init__(self, t: _Optional[float] = ..., reading: _Optional[float] = ...) -> None: ...

class Poke(_message.Message):
    __slots__ = ("series",)
    SERIES_FIELD_NUMBER: _ClassVar[int]
    series: _containers.RepeatedCompositeFieldContainer[PokePoint]
    def __init__(self, series: _Optional[_Iterable[_Union[PokePoint, _Mapping]]] = ...) -> None: ...

class Views(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class Record(_message.Message):
    __slots__ = ("id", "robot_id", "object_id", "captured_at", "meta_json", "grasp", "push", "poke", "views", "images")
    ID_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    CAPTURED_AT_FIELD_NUMBER: _ClassVar[int]
    META_JSON_FIELD_NUMBER: _ClassVar[int]
    GRASP_FIELD_NUMBER: _ClassVar[int]
    PUSH_FIELD_NUMBER: _ClassVar[int]
    POKE_FIELD_NUMBER: _ClassVar[int]
    VIEWS_FIELD_NUMBER: _ClassVar[int]
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    id: str
    robot_id: str
    object_id: str
    captured_at: _timestamp_pb2.Timestamp
    meta_json: str
    grasp: Grasp
    push: Push
    poke: Poke
    views: Views
    images: _containers.RepeatedCompositeFieldContainer[Image]
    def __init__(self, id: _Optional[str] = ..., robot_id: _Optional[str] = ..., object_id: _Optional[str] = ..., captured_at: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., meta_json: _Optional[str] = ..., grasp: _Optional[_Union[Grasp, _Mapping]] = ..., push: _Optional[_Union[Push, _Mapping]] = ..., poke: _Optional[_Union[Poke, _Mapping]] = ..., views: _Optional[_Union[Views, _Mapping]] = ..., images: _Optional[_Iterable[_Union[Image, _Mapping]]] = ...) -> None: ...

class Ack(_message.Message):
    __slots__ = ("id", "status", "reason", "index")
    class Status(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        STATUS_UNSPECIFIED: _ClassVar[Ack.Status]
        CREATED: _ClassVar[Ack.Status]
        DUPLICATE: _ClassVar[Ack.Status]
        CONFLICT: _ClassVar[Ack.Status]
        INVALID: _ClassVar[Ack.Status]
    STATUS_UNSPECIFIED: Ack.Status
    CREATED: Ack.Status
    DUPLICATE: Ack.Status
    CONFLICT: Ack.Status
    INVALID: Ack.Status
    ID_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    id: str
    status: Ack.Status
    reason: str
    index: int
    def __init__(self, id: _Optional[str] = ..., status: _Optional[_Union[Ack.Status, str]] = ..., reason: _Optional[str] = ..., index: _Optional[int] = ...) -> None: ...
