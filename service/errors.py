"""The JSON error object of the API, {"error": {"code", "message", "errors"?}}, and its handlers:
the one map from domain errors (model/errors.py, service/meshes.py's MeshError, service/limits.py's
Overloaded) to HTTP answers.

Messages are ours: library exception text and local paths never reach a client (they go to the
log). A request with several validation problems gets them all in `errors`, beside the first
one's `code` and `message`.
"""

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from model.errors import DomainError
from service.limits import Overloaded
from service.meshes import MeshError

CLIENT_CLOSED = 499  # nginx's code for "client closed the request": logged, never sent


class ApiError(Exception):
    def __init__(self, status: int, code: str, message: str, errors: list[dict] | None = None,
                 headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status, self.code, self.message = status, code, message
        self.errors, self.headers = errors, headers


class ClientDisconnected(StarletteHTTPException):
    """The client hung up before its body arrived (raised from the body reader, service/
    middleware.py); an HTTPException so that FastAPI's body parsing lets it through."""

    def __init__(self):
        super().__init__(CLIENT_CLOSED, "The client closed the connection.")


def error_response(status: int, code: str, message: str, headers=None,
                   errors: list[dict] | None = None) -> JSONResponse:
    error = {"code": code, "message": message}
    if errors:
        error["errors"] = errors
    return JSONResponse(status_code=status, headers=headers, content={"error": error})


def _field(loc) -> str:
    return ".".join(str(part) for part in loc if part != "body")


BOUNDS = {"less_than_equal": "at most", "greater_than_equal": "at least",
          "less_than": "less than", "greater_than": "greater than"}


def _problem(detail: dict) -> dict:
    """One validation problem as {"code", "field", "message"}, in our words."""
    kind, where = detail.get("type", ""), _field(detail.get("loc", ()))
    if kind == "json_invalid":
        return {"code": "invalid_json", "field": "",
                "message": "The request body is not valid JSON (UTF-8)."}
    message = "unknown field" if kind == "extra_forbidden" else detail.get("msg", "invalid value")
    bound = next(iter((detail.get("ctx") or {}).values()), None) if kind in BOUNDS else None
    if isinstance(bound, (int, float)):  # not "less than or equal to 3402823466385288600..."
        message = f"Input should be {BOUNDS[kind]} {bound:g}" if isinstance(bound, float) else \
            f"Input should be {BOUNDS[kind]} {bound}"
    if kind == "value_error":  # our model validators: "Value error, <our sentence>"
        message = message.removeprefix("Value error, ")
    return {"code": "invalid_request", "field": where,
            "message": f"{where}: {message}" if where else message}


def validation_problems(error: RequestValidationError | ValidationError) -> list[dict]:
    return [_problem(detail) for detail in error.errors()]


def validation_api_error(error: RequestValidationError | ValidationError) -> ApiError:
    problems = validation_problems(error) or [{"code": "invalid_request", "field": "",
                                               "message": "invalid request"}]
    return ApiError(422, problems[0]["code"], problems[0]["message"], errors=problems)


def describe_validation_error(error: RequestValidationError | ValidationError) -> str:
    """One sentence for the first problem of a request or pydantic validation error."""
    return validation_api_error(error).message


# Domain error codes answered with another status than 422 (Unprocessable Content).
DOMAIN_STATUS = {"unsupported_media_type": 415, "overloaded": 503}


def domain_api_error(error: DomainError | MeshError | Overloaded) -> ApiError:
    """A domain error as its HTTP answer."""
    if isinstance(error, Overloaded):
        return ApiError(503, "overloaded", str(error),
                        headers={"Retry-After": str(error.retry_after_s)})
    return ApiError(DOMAIN_STATUS.get(error.code, 422), error.code, error.message)


STATUS_CODES = {401: "unauthorized", 404: "not_found", 405: "method_not_allowed",
                406: "not_acceptable", 408: "request_timeout", 413: "payload_too_large",
                415: "unsupported_media_type", 429: "rate_limited", 503: "not_ready"}
MESSAGES = {404: "No such route.", 405: "Method not allowed on this route."}


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def api_error(_: Request, error: ApiError):
        return error_response(error.status, error.code, error.message, error.headers,
                              error.errors)

    async def domain_error(_: Request, error: DomainError | MeshError | Overloaded):
        api = domain_api_error(error)
        return error_response(api.status, api.code, api.message, api.headers)

    for domain in (DomainError, MeshError, Overloaded):
        app.add_exception_handler(domain, domain_error)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, error: RequestValidationError):
        api = validation_api_error(error)
        return error_response(422, api.code, api.message, errors=api.errors)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, error: StarletteHTTPException):
        if error.status_code == CLIENT_CLOSED:
            return Response(status_code=CLIENT_CLOSED)  # nobody is listening
        if error.status_code == 400:  # the framework could not parse the body's bytes
            if request.headers.get("content-type", "").lower().startswith("multipart/"):
                return error_response(422, "invalid_multipart",
                                      "The multipart/form-data body cannot be parsed.")
            return error_response(422, "invalid_json",
                                  "The request body is not valid JSON (UTF-8).")
        code = STATUS_CODES.get(error.status_code, "http_error")
        message = MESSAGES.get(error.status_code, str(error.detail))
        return error_response(error.status_code, code, message, error.headers)

    @app.exception_handler(Exception)
    async def unexpected(_: Request, error: Exception):  # the server logs the traceback
        return error_response(500, "internal_error", "The server failed to handle the request.")
