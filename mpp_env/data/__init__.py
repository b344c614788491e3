"""Canonical scenarios, their enums, and the on-disk ScenarioStore."""

from mpp_env.data.enums import LaneRelation, ObjectType, PolylineType, SignalState
from mpp_env.data.formats import read
from mpp_env.data.scenario import Scenario, ScenarioError, polylines_from_list, rotate, wrap_angle
from mpp_env.data.store import ScenarioStore, ScenarioStoreWriter, StoreError, resolve_store_path, write_store

__all__ = [
    "LaneRelation",
    "ObjectType",
    "PolylineType",
    "Scenario",
    "ScenarioError",
    "ScenarioStore",
    "ScenarioStoreWriter",
    "SignalState",
    "StoreError",
    "polylines_from_list",
    "read",
    "resolve_store_path",
    "rotate",
    "wrap_angle",
    "write_store",
]
