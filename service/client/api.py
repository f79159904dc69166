"""The farm's REST API as the client uses it: one httpx client, every failure one line (CliError)."""
from __future__ import annotations

import sys
import time

import httpx

from service import keys
from service.cli import CliError
from service.client.settings import ClientSettings
from service.settings import redacted


class Unavailable(CliError):
    """The server could not be reached or answered 503 (it, or its Redis, is restarting): worth
    asking again for a read, never for a submission (which may have been made)."""


def error_text(resp: httpx.Response) -> str:
    """The API's error body in one line: its `detail` message, or each field at fault as loc: msg."""
    try:
        detail = resp.json().get("detail")
    except (ValueError, AttributeError):
        if "html" in resp.headers.get("content-type", ""):  # another server's error page: its markup
            return f"{resp.reason_phrase} (an HTML page, not the API's JSON)"  # spanned many lines
        return " ".join(resp.text.split())[:200] or resp.reason_phrase
    if isinstance(detail, list):
        return "; ".join(f"{'.'.join(str(p) for p in e.get('loc', []))}: {e.get('msg', '')}"
                         if isinstance(e, dict) else str(e) for e in detail)
    return str(detail)


class FarmClient:
    def __init__(self, settings: ClientSettings):
        # as messages name it: a password in the URL (https://user:pw@host) was repeated in each
        self.server = redacted(settings.server)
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
            raise Unavailable(f"cannot reach the tolfarm server at {self.server} ({reason}); "
                              "set --server or TOLFARM_SERVER") from None
        if resp.status_code >= 400 and resp.status_code not in ok:
            hint = " (set --token or TOLFARM_TOKEN)" if resp.status_code == 401 else ""
            if "json" not in resp.headers.get("content-type", ""):  # the API answers JSON only
                hint += f": is {self.server} a tolfarm API?"
            error = Unavailable if resp.status_code == 503 else CliError
            raise error(f"{method} {path}: HTTP {resp.status_code}: {error_text(resp)}{hint}")
        return resp

    def poll(self, path: str, *, fields: tuple[str, ...] = (), retry_s: float = keys.CLIENT_WAIT_RETRY_S,
             sleep=time.sleep, clock=time.monotonic):
        """GET path as JSON, asking again while the server is unavailable (Unavailable: connection
        refused, 503) with a backoff, saying so on stderr, for at most retry_s seconds; then the
        last error, with how long it was tried. For reads while waiting on a job, which carries
        on whatever the API does."""
        deadline, delay = clock() + retry_s, keys.CLIENT_BACKOFF_BASE
        while True:
            try:
                return self.json("GET", path, fields=fields)
            except Unavailable as exc:
                if clock() + delay > deadline:
                    raise CliError(f"{exc} (still, after retrying for {retry_s:.0f} s)") from None
                print(f"tolfarm: {exc}; retrying in {delay:.1f} s", file=sys.stderr, flush=True)
                sleep(delay)
                delay = min(2 * delay, keys.CLIENT_BACKOFF_CAP)

    def json(self, method: str, path: str, *, fields: tuple[str, ...] = (), **kw) -> dict:
        """The answer's JSON object, which must hold `fields` (those the caller reads): another
        server's JSON (an array, an object of its own) was a KeyError or TypeError traceback."""
        resp = self.request(method, path, **kw)
        try:
            body = resp.json()
        except ValueError:
            raise CliError(f"{method} {path}: the server answered {resp.status_code} without JSON: is "
                           f"{self.server} a tolfarm API?") from None
        missing = [f for f in fields if f not in body] if isinstance(body, dict) else None
        if missing is None or missing:
            what = f"has no {', '.join(map(repr, missing))}" if missing else "is not a JSON object"
            raise CliError(f"{method} {path}: the server's answer {what}: is {self.server} a tolfarm API?")
        return body
