"""Object store: the only way artifacts move between the API and the stage workers."""

from shared.store.base import ObjectInfo, ObjectStore, PrefixedStore, validate_key
from shared.store.factory import build_store
from shared.store.local import LocalStore

__all__ = ["ObjectInfo", "ObjectStore", "PrefixedStore", "LocalStore", "build_store", "validate_key"]
