"""A Python client of the REST control plane (what `lowfc ctl` uses).

    from lowfc.clients.control import ControlClient
    with ControlClient("http://127.0.0.1:8000", token="...") as ctl:
        ctl.set_loop("closed"); ctl.set_gains(0.4, 0.99); print(ctl.status().last_estimate)

Every call returns the service's document typed (``lowfc.schemas``: ``Status``, ``Health``,
``ModelSummary``), the same models the REST routes declare; ``.model_dump()`` gives the JSON.
"""

from __future__ import annotations

import httpx
from pydantic import BaseModel, ValidationError

from ..schemas import Health, ModelList, ModelSummary, Status

__all__ = ["ControlClient", "ControlError"]


class ControlError(RuntimeError):
    """The control plane refused a request; ``status_code`` and the server's ``detail``."""

    def __init__(self, status_code: int, detail):
        super().__init__(f"{status_code}: {detail}")
        self.status_code = status_code
        self.detail = detail


class ControlClient:
    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None, timeout: float = 5.0):
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=base_url, headers=headers, timeout=timeout)

    def close(self) -> None:
        self._http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _call(self, method: str, path: str, body: dict | None = None, model: type[BaseModel] = Status):
        try:
            r = self._http.request(method, path, json=body)
        except httpx.HTTPError as e:
            raise ControlError(0, f"cannot reach the control plane at {self._http.base_url}: {e}") from None
        if r.status_code >= 400:
            try:
                detail = r.json().get("detail", r.text)
            except ValueError:
                detail = r.text
            if isinstance(detail, list):  # 422: say which field
                detail = "; ".join(f"{'.'.join(str(x) for x in d.get('loc', [])[1:])}: {d.get('msg')}" for d in detail)
            raise ControlError(r.status_code, detail)
        try:
            return model.model_validate(r.json())
        except (ValueError, ValidationError) as e:
            raise ControlError(r.status_code, f"{method} {path} answered what is not a {model.__name__}: "
                                              f"{str(e).splitlines()[0]}") from None

    def health(self) -> Health:
        """The loop thread's liveness; a 503 (stuck or dead) raises ControlError."""
        return self._call("GET", "/health", model=Health)

    def status(self) -> Status:
        return self._call("GET", "/status")

    def set_loop(self, state: str) -> Status:
        return self._call("PUT", "/loop", {"state": state})

    def reset(self) -> Status:
        return self._call("POST", "/loop/reset")

    def set_estimator(self, algorithm: str, model: str | None = None) -> Status:
        body = {"algorithm": algorithm}
        if model:
            body["model"] = model
        return self._call("PUT", "/estimator", body)

    def set_gains(self, gain: float | None = None, leak: float | None = None,
                  first_step_gain: float | None = None) -> Status:
        """Change the gains; one left None keeps the service's value."""
        body = {k: v for k, v in (("gain", gain), ("leak", leak), ("first_step_gain", first_step_gain)) if v is not None}
        return self._call("PUT", "/gains", body)

    def models(self) -> list[ModelSummary]:
        return self.model_list().models

    def model_list(self) -> ModelList:
        """The models and the directory they are in."""
        return self._call("GET", "/models", model=ModelList)

    def load_model(self, name: str) -> Status:
        return self._call("POST", "/models/load", {"name": name})
