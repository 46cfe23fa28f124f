"""Domain errors: what a request asked that the model cannot do, each with a `code` for the
API. Model and service code raise these (never an HTTP status); `service/errors.py` is the one
map from them to HTTP answers. Imports nothing, so every layer can raise them."""


class DomainError(ValueError):
    """A request's content that cannot be served; `code` names the kind, the message is for the
    client (no paths, no library text)."""

    code = "invalid_request"

    def __init__(self, message: str, code: str | None = None):
        super().__init__(message)
        if code is not None:
            self.code = code

    @property
    def message(self) -> str:
        return str(self)


class CategoryError(DomainError):
    """A pose category the bundle does not know, or categories asked of a bundle without them."""

    code = "unknown_pose_category"

    @property
    def message(self) -> str:
        return f"{self}."


class FitError(DomainError):
    """A surface that cannot be fitted; `code` names the reason (ambiguous_axes, not_a_human,
    ...)."""

    def __init__(self, code: str, message: str):
        super().__init__(message, code)


class OutOfRange(DomainError):
    """A network output that is not finite in float32 (inputs far outside the training data,
    such as latents of 1e38): the input's fault."""

    code = "out_of_range"

    def __init__(self, what: str):
        super().__init__(f"The {what} overflows float32 inside the networks; send values on the "
                         "scale of the data (latents of a few units, vertices in metres).")


class InvalidLatent(DomainError):
    """A latent code of the wrong size."""

    code = "invalid_latent"


class BodyConditionError(DomainError):
    """Body conditions no body of the bundle can meet, or a bundle without them asked for
    some; `condition` names the one at fault."""

    code = "unmet_body_condition"

    def __init__(self, message: str, condition: str | None = None):
        super().__init__(message)
        self.condition = condition
