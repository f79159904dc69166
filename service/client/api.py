"""The farm's REST API as the client uses it: one httpx client, every failure one line (CliError)."""
from __future__ import annotations

import httpx

from service.cli import CliError
from service.client.settings import ClientSettings


def error_text(resp: httpx.Response) -> str:
    """The API's error body in one line: its `detail` message, or each field at fault as loc: msg."""
    try:
        detail = resp.json().get("detail")
    except (ValueError, AttributeError):
        return resp.text.strip()[:200] or resp.reason_phrase
    if isinstance(detail, list):
        return "; ".join(f"{'.'.join(str(p) for p in e.get('loc', []))}: {e.get('msg', '')}"
                         if isinstance(e, dict) else str(e) for e in detail)
    return str(detail)


class FarmClient:
    def __init__(self, settings: ClientSettings):
        self.server = settings.server
        headers = {"Authorization": f"Bearer {settings.token}"} if settings.token else {}
        self.http = httpx.Client(base_url=settings.server, headers=headers, timeout=settings.timeout)

    def __enter__(self) -> "FarmClient":
        return self

    def __exit__(self, *exc) -> None:
        self.http.close()

    def request(self, method: str, path: str, ok: tuple[int, ...] = (), **kw) -> httpx.Response:
        """The response; CliError if the server cannot be reached or answers an error status not
        in `ok`."""
        try:
            resp = self.http.request(method, path, **kw)
        except httpx.TransportError as exc:
            reason = str(exc) or type(exc).__name__
            raise CliError(f"cannot reach the tolfarm server at {self.server} ({reason}); "
                           "set --server or TOLFARM_SERVER") from None
        if resp.status_code >= 400 and resp.status_code not in ok:
            hint = " (set --token or TOLFARM_TOKEN)" if resp.status_code == 401 else ""
            raise CliError(f"{method} {path}: HTTP {resp.status_code}: {error_text(resp)}{hint}")
        return resp

    def json(self, method: str, path: str, **kw):
        resp = self.request(method, path, **kw)
        try:
            return resp.json()
        except ValueError:
            raise CliError(f"{method} {path}: the server answered {resp.status_code} without JSON: is "
                           f"{self.server} a tolfarm API?") from None
