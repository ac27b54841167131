"""A cap on every request body but a multipart upload (JSON, whatever type it claims or none), enforced while it
is read (a declared Content-Length is refused at once, a chunked body once it passes the cap), so an oversized
`options` object never reaches memory or Redis."""

from __future__ import annotations

from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from shared.errors import ErrorCode, Sitcoms3dError


def _too_large(limit: int) -> Sitcoms3dError:
    return Sitcoms3dError(f"the JSON body exceeds {limit} bytes", ErrorCode.FILE_TOO_LARGE)


class JsonBodyLimit:
    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        headers = dict(scope.get("headers") or []) if scope["type"] == "http" else {}
        # Every body but a multipart upload (capped per file by the upload path) is capped, whatever it claims to be.
        if scope["type"] != "http" or headers.get(b"content-type", b"").lower().startswith(b"multipart/form-data"):
            await self.app(scope, receive, send)
            return
        declared = headers.get(b"content-length", b"")
        if declared.isdigit() and int(declared) > self.max_bytes:
            err = _too_large(self.max_bytes)
            body = {"error": {"code": err.code.value, "message": f"{err.message} (Content-Length {int(declared)})"}}
            await JSONResponse(body, status_code=413)(scope, receive, send)
            return
        received = 0

        async def limited() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise _too_large(self.max_bytes)  # answered as 413 by the app's error handler
            return message

        await self.app(scope, limited, send)
