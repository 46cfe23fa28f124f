"""The HTTP ceiling of this machine: an ASGI app answering every request with prebuilt bytes.

    DSPP_STATIC_BYTES=1100000 uvicorn bench.static_app:app
"""

import os

BODY = b"x" * int(os.environ.get("DSPP_STATIC_BYTES", "1024"))
HEADERS = [(b"content-type", b"application/octet-stream"),
           (b"content-length", str(len(BODY)).encode())]


async def app(scope, receive, send):
    if scope["type"] != "http":
        return
    more = True
    while more:  # drain the request body, as the real service must
        message = await receive()
        more = message.get("more_body", False)
    await send({"type": "http.response.start", "status": 200, "headers": HEADERS})
    await send({"type": "http.response.body", "body": BODY})
