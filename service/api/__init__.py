"""The FastAPI control plane."""

from .app import create_app

__all__ = ["create_app"]
