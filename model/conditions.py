"""Body conditions: what a client may ask of a body (sex, age, height, mass, BMI, waist), and the
table of the training bodies' values that the conditional shape prior draws its conditions from.

The shape GAN is conditioned on a body's sex blend, age, height, mass and waist (the table's
columns, `COLUMNS`). A draw picks a row of the table among the rows that meet the request (adults
18-80 when no age is asked), generates a body for it, and measures it: a body whose measured
height, mass, BMI or waist falls outside the asked range is drawn again (model/humans.py). Drawing
the conditions from real bodies keeps their joint distribution real: no tall four-year-olds.
"""

from dataclasses import dataclass, fields

import numpy as np
import torch

from model.errors import BodyConditionError

COLUMNS = ("sex_blend", "age_years", "height_m", "mass_kg", "waist_m")
SEX_BLEND, AGE, HEIGHT, MASS, WAIST = range(len(COLUMNS))
ADULT_AGES = (18.0, 80.0)  # the draw when no age is asked: the population served before
# anny's gender parameter: 0 male, 1 female; its calibrated distribution takes the boys'
# heights and weights up to 0.5 and the girls' above.
SEXES = {"male": (0.0, 0.5), "female": (0.5, 1.0)}
UNITS = {"sex": "female or male", "age": "years", "height_m": "m", "mass_kg": "kg",
         "bmi": "kg/m^2", "waist_m": "m"}
MEASURED = ("height_m", "mass_kg", "bmi", "waist_m")
# A generated body measures close to its conditions, not exactly (0.72 cm, 0.99 kg and 0.71 cm
# RMS off them; BMI about 0.4): a training body this far outside an asked range may still give a
# body inside it. Draws pick from the bodies of the range widened by this much and keep those
# that measure inside it, so the served bodies reach its edges as real ones do; picking from 1 cm
# inside it left them short there (height KS 0.148 in adults of 1.50-1.60 m, the ceiling 0.067).
REACH = {"height_m": 0.007, "mass_kg": 1.0, "bmi": 0.4, "waist_m": 0.007}


@dataclass(frozen=True)
class BodyRequest:
    """What a client asks of a body; every field optional. Ranges are [min, max], inclusive."""

    sex: str | None = None
    age: tuple[float, float] | None = None
    height_m: tuple[float, float] | None = None
    mass_kg: tuple[float, float] | None = None
    bmi: tuple[float, float] | None = None
    waist_m: tuple[float, float] | None = None

    def __post_init__(self):
        if self.sex is not None and self.sex not in SEXES:
            raise BodyConditionError(f"sex must be one of {', '.join(SEXES)}, got {self.sex!r}")
        for name in ("age", *MEASURED):
            bounds = getattr(self, name)
            if bounds is not None and not (len(bounds) == 2 and bounds[0] <= bounds[1]):
                raise BodyConditionError(f"{name} must be [min, max] with min <= max, got "
                                         f"{list(bounds)}")

    @property
    def asked(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)
                if getattr(self, f.name) is not None}

    @property
    def measured(self) -> dict[str, tuple[float, float]]:
        """The ranges a drawn body is measured against."""
        return {name: bounds for name, bounds in self.asked.items() if name in MEASURED}


DEFAULT_BODY = BodyRequest()


def condition_table(params: dict) -> np.ndarray:
    """(N, len(COLUMNS)) float32 conditions of a shape data set's bodies (its `shapes.npz`)."""
    labels = list(params["phenotype_labels"])
    sex = params["phenotypes"][:, labels.index("gender")]
    return np.stack([sex, params["age_years"], params["height_m"], params["mass_kg"],
                     params["waist_m"]], axis=1).astype(np.float32)


def table_values(table: torch.Tensor) -> dict[str, torch.Tensor]:
    """Each request field's value per row of the table (the sex blend for `sex`, BMI derived)."""
    height, mass = table[:, HEIGHT].double(), table[:, MASS].double()
    return {"sex": table[:, SEX_BLEND].double(), "age": table[:, AGE].double(),
            "height_m": height, "mass_kg": mass, "bmi": mass / height.square(),
            "waist_m": table[:, WAIST].double()}


def spans(table: torch.Tensor) -> dict:
    """The range of every condition over the table: what /v1/models lists and 422s name."""
    values = table_values(table)
    out = {"sex": sorted(SEXES)}
    for name in ("age", *MEASURED):
        out[name] = [round(float(values[name].min()), 3), round(float(values[name].max()), 3)]
    return out


def _within(values: torch.Tensor, bounds: tuple[float, float]) -> torch.Tensor:
    return (values >= bounds[0]) & (values <= bounds[1])


def matching_rows(table: torch.Tensor, request: BodyRequest) -> torch.Tensor:
    """Indices of the rows that meet the request (adults when it asks no age); a request that
    no row meets raises BodyConditionError naming the condition and the range the table spans."""
    values, span = table_values(table), spans(table)
    asked = {"age": ADULT_AGES, **request.asked}
    if request.sex is not None:
        low, high = SEXES[request.sex]
        asked["sex"] = (low, high)
    mask = torch.ones(len(table), dtype=torch.bool)
    for name, bounds in asked.items():
        alone = _within(values[name], bounds)
        if request.sex == "female" and name == "sex":  # 0.5 itself is a boy's, as in anny
            alone &= values[name] != 0.5
        if not alone.any():
            what = request.sex if name == "sex" else f"{list(bounds)} {UNITS[name]}"
            raise BodyConditionError(f"no body of this bundle has {name} {what}: its bodies "
                                     f"span {name} {span[name]}", condition=name)
        mask &= alone
    if not mask.any():
        described = ", ".join(f"{name} {list(bounds) if name != 'sex' else request.sex}"
                              for name, bounds in asked.items())
        raise BodyConditionError(f"no body of this bundle meets these conditions together "
                                 f"({described}); each alone is met", condition="combination")
    return mask.nonzero()[:, 0]


def reaching_rows(table: torch.Tensor, request: BodyRequest) -> torch.Tensor:
    """The rows whose measured values lie inside the asked ranges widened by REACH: those of
    `matching_rows` (which refuses a request that no row meets) and the ones just outside."""
    rows = matching_rows(table, request)
    if not request.measured:
        return rows
    wider = {name: (low - REACH[name], high + REACH[name])
             for name, (low, high) in request.measured.items()}
    return matching_rows(table, BodyRequest(**{**request.asked, **wider}))


def measured_values(height_m: torch.Tensor, mass_kg: torch.Tensor, waist_m: torch.Tensor
                    ) -> torch.Tensor:
    """(B, len(MEASURED)) float64 measured values of bodies, in MEASURED's order."""
    height, mass = height_m.double().cpu(), mass_kg.double().cpu()
    return torch.stack([height, mass, mass / height.square(), waist_m.double().cpu()], dim=1)


def measured_bounds(bodies: list[BodyRequest]) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, len(MEASURED)) lower and upper bounds of each body's measured ranges (infinite where
    it asks none)."""
    low = torch.full((len(bodies), len(MEASURED)), -torch.inf, dtype=torch.float64)
    high = torch.full_like(low, torch.inf)
    for row, body in enumerate(bodies):
        for name, (lo, hi) in body.measured.items():
            low[row, MEASURED.index(name)], high[row, MEASURED.index(name)] = lo, hi
    return low, high
