"""Request checks that the routes and the work share, free of the web framework: they raise the
domain errors of model/errors.py, which service/errors.py answers."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from model.errors import DomainError, OutOfRange

if TYPE_CHECKING:
    from model.conditions import BodyRequest
    from model.humans import HumanModel


def require_finite(what: str, *arrays) -> None:
    """OutOfRange unless every array (torch or numpy) is finite in float32."""
    for array in arrays:
        if array is None:
            continue
        if hasattr(array, "detach") and array.device.type != "cpu":  # a torch tensor
            finite = array.numel() == 0 or bool(array.detach().abs().amax().isfinite())
        elif hasattr(array, "detach"):  # numpy: a tenth of torch's cost for a pose
            finite = bool(np.isfinite(array.detach().numpy()).all())
        else:
            with np.errstate(over="ignore", invalid="ignore"):
                finite = bool(np.isfinite(np.asarray(array, dtype=np.float32)).all())
        if not finite:
            raise OutOfRange(what)


def check_categories(humans: HumanModel, what: str, names: list[str] | None) -> None:
    """Reject a bad pose_category before any work (and before a shape-only request ignores
    it): DomainError, or model.errors.CategoryError for a category the bundle lacks."""
    if names and what == "shape":
        raise DomainError("pose_category applies to what=human or pose.")
    humans.resolve_categories(names)


def check_body(humans: HumanModel, what: str, body: BodyRequest | None) -> None:
    """Reject body conditions before any work: DomainError for a pose, BodyConditionError for
    conditions no body of the bundle meets."""
    if body is None:
        return
    if what == "pose":
        raise DomainError("body applies to what=human or shape.")
    humans.candidate_rows(body)
