"""The robot side of Curiosity: an SDK any robot can use (records, spool, REST and gRPC delivery)
and a simulated tabletop robot (curiosity.robot.sim) that collects the paper's four interactions and
sends them through it. Nothing here touches the server's database or files: only its public API."""

from curiosity.robot.client import Client, DeliveryError
from curiosity.robot.records import Grasp, Image, Poke, Push, Record, RecordError, stable_id
from curiosity.robot.spool import Spool
from curiosity.robot.transports import Ack, AuthError, TransientError

__all__ = [
    "Ack",
    "AuthError",
    "Client",
    "DeliveryError",
    "Grasp",
    "Image",
    "Poke",
    "Push",
    "Record",
    "RecordError",
    "Spool",
    "TransientError",
    "stable_id",
]
