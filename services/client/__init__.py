"""Typed Python client of the sitcoms3d HTTP API (used by `sitcoms3d submit`)."""

from services.client.http import ApiError, ClientConfig, Sitcoms3dClient

__all__ = ["ApiError", "ClientConfig", "Sitcoms3dClient"]
