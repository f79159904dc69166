"""The client's configuration: which farm to talk to and the token to show it.

Flags override the environment: `ClientSettings(server=args.server)`. Variables: TOLFARM_SERVER (the
API's base URL, default http://127.0.0.1:8000) and TOLFARM_TOKEN (sent as `Authorization: Bearer`).
"""
from __future__ import annotations

import re
from urllib.parse import urlsplit

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from service.settings import PREFIX, redacted


class ClientSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix=PREFIX, extra="ignore", frozen=True)

    server: str = Field("http://127.0.0.1:8000", description="base URL of the tolfarm API")
    token: str | None = Field(None, description="API token (the farm's TOLFARM_API_TOKENS), if it needs one")
    # at most a day: TOLFARM_TIMEOUT=inf was an OverflowError traceback from the socket's settimeout
    timeout: float = Field(30.0, gt=0, le=86_400, description="seconds per HTTP request")

    @field_validator("server")
    @classmethod
    def _http_url(cls, v: str) -> str:
        parts = urlsplit(v)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"{redacted(v)!r} is not an http:// or https:// URL")
        return v.rstrip("/")

    @field_validator("token")
    @classmethod
    def _header_safe(cls, v: str | None) -> str | None:
        # sent in a header: "été" raised UnicodeEncodeError (a traceback) and "a\nb" was said to be
        # the server unreachable (a bad-input sweep, session 33)
        if v is not None and not re.fullmatch(r"[!-~]*", v):
            raise ValueError("a token is printable ASCII without spaces")
        return v
