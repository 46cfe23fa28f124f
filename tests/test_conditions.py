"""Body conditions (issue 25): the table a draw picks from, the conditioned shape prior of a
tiny bundle, and the `body` field of /v1/sample and the phenotype of /v1/reconstruct on the
committed default bundle."""

import time

import numpy as np
import pytest
import torch

from model.bundle import load_bundle
from model.conditions import (
    DEFAULT_BODY,
    MEASURED,
    BodyRequest,
    matching_rows,
    measured_bounds,
    spans,
)
from model.errors import BodyConditionError
from model.humans import BODY_REDRAWS, HumanModel

from helpers import ready_client

# sex blend (anny: 0 male, 1 female), age, height, mass, waist of seven bodies
TABLE = torch.tensor([[0.9, 5.0, 1.10, 19.0, 0.55], [0.1, 8.0, 1.28, 26.0, 0.60],
                      [0.8, 30.0, 1.62, 58.0, 0.72], [0.2, 45.0, 1.80, 90.0, 0.98],
                      [0.7, 70.0, 1.58, 66.0, 0.85], [0.3, 75.0, 1.75, 75.0, 0.90],
                      [0.5, 50.0, 1.70, 70.0, 0.88]])


def test_the_default_draw_takes_adults_and_each_condition_filters_the_table():
    assert matching_rows(TABLE, DEFAULT_BODY).tolist() == [2, 3, 4, 5, 6]
    assert matching_rows(TABLE, BodyRequest(sex="female")).tolist() == [2, 4]
    assert matching_rows(TABLE, BodyRequest(sex="male")).tolist() == [3, 5, 6]  # 0.5: a boy's
    assert matching_rows(TABLE, BodyRequest(age=(2.0, 12.0))).tolist() == [0, 1]
    assert matching_rows(TABLE, BodyRequest(sex="male", bmi=(25.0, 30.0))).tolist() == [3]
    assert matching_rows(TABLE, BodyRequest(height_m=(1.7, 1.9), waist_m=(0.89, 1.0))).tolist() \
        == [3, 5]
    assert matching_rows(TABLE, BodyRequest(bmi=(24.0, 25.0))).tolist() == [5, 6]


def test_conditions_no_body_meets_are_refused_naming_the_condition_and_the_span():
    with pytest.raises(BodyConditionError) as error:
        matching_rows(TABLE, BodyRequest(age=(200.0, 300.0)))
    assert error.value.condition == "age" and "[5.0, 75.0]" in str(error.value)
    with pytest.raises(BodyConditionError) as error:
        matching_rows(TABLE, BodyRequest(height_m=(2.6, 3.0)))
    assert error.value.condition == "height_m" and "1.1, 1.8" in str(error.value)
    with pytest.raises(BodyConditionError) as error:  # each alone is met, not together
        matching_rows(TABLE, BodyRequest(age=(2.0, 12.0), height_m=(1.5, 1.9)))
    assert error.value.condition == "combination"
    with pytest.raises(BodyConditionError):
        BodyRequest(age=(40.0, 20.0))
    with pytest.raises(BodyConditionError):
        BodyRequest(sex="other")


def test_measured_bounds_are_infinite_where_nothing_is_asked():
    low, high = measured_bounds([DEFAULT_BODY, BodyRequest(bmi=(18.5, 25.0))])
    assert torch.isinf(low[0]).all() and torch.isinf(high[0]).all()
    assert low[1, MEASURED.index("bmi")] == 18.5 and high[1, MEASURED.index("bmi")] == 25.0
    assert spans(TABLE)["sex"] == ["female", "male"]


# --- the conditioned prior of a tiny bundle ------------------------------------------------

@pytest.fixture(scope="module")
def humans(tiny_bundle) -> HumanModel:
    return HumanModel(load_bundle(tiny_bundle))


def test_a_tiny_bundle_is_conditioned_on_its_bodies(humans, tiny_shapes):
    assert humans.body_conditioned
    assert len(humans.condition_table) == len(tiny_shapes.split("train"))
    # the default draw is the draw of the seeds' codes, whatever the batch
    shapes = humans.sample_shapes(list(range(5)))
    assert torch.equal(shapes.codes, humans.shape_codes_from_seeds(list(range(5))))
    alone = humans.sample_shapes([3]).rest_vertices[0]
    assert torch.equal(alone, shapes.rest_vertices[3])


def test_every_body_meets_its_measured_range_alone_or_in_a_batch(humans):
    heights = humans.condition_table[:, 2]
    low, high = float(heights.quantile(0.3)), float(heights.quantile(0.7))
    body = BodyRequest(height_m=(low, high))
    seeds = list(range(100, 116))
    shapes = humans.sample_shapes(seeds, bodies=[body] * len(seeds))
    measured = shapes.measurements["height_m"]
    assert ((measured >= low) & (measured <= high)).all(), measured
    mixed = humans.sample_shapes([0, 105, 1], bodies=[None, body, None])
    assert torch.equal(mixed.rest_vertices[1], shapes.rest_vertices[5])
    assert torch.equal(mixed.codes[0], humans.sample_shapes([0]).codes[0])


def test_a_range_too_narrow_to_measure_runs_out_of_redraws_quickly(humans):
    height = float(humans.condition_table[0, 2])
    started = time.perf_counter()
    with pytest.raises(BodyConditionError) as error:
        humans.sample_shapes([7], bodies=[BodyRequest(height_m=(height, height))])
    assert f"{BODY_REDRAWS + 1} draws" in str(error.value)
    assert time.perf_counter() - started < 10.0


def test_the_phenotype_estimate_reads_sex_and_age_from_the_code(humans):
    [row] = humans.phenotypes(humans.sample_shapes([0]))
    assert set(row) == {"height_m", "mass_kg", "bmi", "sex_blend", "sex", "age_years"}
    assert 0.0 <= row["sex_blend"] <= 1.0
    assert row["bmi"] == pytest.approx(row["mass_kg"] / row["height_m"] ** 2, rel=1e-3)


# --- the API, on the committed default bundle ----------------------------------------------

@pytest.fixture(scope="module")
def client():
    with ready_client() as client:
        yield client


def shapes_of(client, count=8, seed=0, **body):
    response = client.post("/v1/sample", json={"what": "shape", "format": "json", "count": count,
                                               "seed": seed, "body": body})
    assert response.status_code == 200, response.text
    return response.json()["samples"]


def test_the_default_bundle_serves_children_the_elderly_and_measured_ranges(client):
    children = shapes_of(client, age=[3, 6])
    assert all(s["measurements"]["height_m"] < 1.35 for s in children), children
    adults = shapes_of(client)
    assert all(s["measurements"]["height_m"] > 1.35 for s in adults)
    women, men = (np.mean([s["measurements"]["height_m"] for s in shapes_of(client, 16, sex=sex)])
                  for sex in ("female", "male"))
    assert men > women + 0.05, (men, women)  # anny's sexes the right way round
    tall = shapes_of(client, sex="male", height_m=[1.85, 1.95], bmi=[27, 33])
    for sample in tall:
        m = sample["measurements"]
        assert 1.85 <= m["height_m"] <= 1.95
        assert 27 <= m["mass_kg"] / m["height_m"] ** 2 <= 33
    # the same seed and conditions give the same body, alone or in a batch
    assert shapes_of(client, count=1, seed=5, age=[3, 6])[0]["vertices"] == \
        shapes_of(client, count=4, seed=2, age=[3, 6])[3]["vertices"]


def test_impossible_conditions_are_422s_that_name_them_at_once(client):
    for body, condition in (({"age": [200, 300]}, "age"), ({"height_m": [2.6, 3.0]}, "height_m"),
                            ({"age": [2, 5], "height_m": [1.8, 2.0]}, "together")):
        started = time.perf_counter()
        response = client.post("/v1/sample", json={"what": "human", "body": body})
        assert time.perf_counter() - started < 0.1 + 0.4  # 100 ms, and a loaded test host
        assert response.status_code == 422, response.text
        error = response.json()["error"]
        assert error["code"] == "unmet_body_condition" and condition in error["message"]
    for body in ({"age": [40, 20]}, {"sex": "other"}, {"age": [1]}, {"weight": [1, 2]}):
        response = client.post("/v1/sample", json={"body": body})
        assert response.status_code == 422 and response.json()["error"]["code"] == \
            "invalid_request", response.text
    response = client.post("/v1/sample", json={"what": "pose", "body": {"age": [20, 30]}})
    assert response.status_code == 422 and "what=human or shape" in response.text


def test_models_lists_the_conditions_and_reconstruct_estimates_the_phenotype(client):
    conditions = client.get("/v1/models").json()["body_conditions"]
    assert conditions["default"] == {"age": [18.0, 80.0]}
    age = conditions["fields"]["age"]
    assert age["unit"] == "years" and age["range"][0] < 3 and age["range"][1] > 79
    child = shapes_of(client, count=1, seed=11, sex="female", age=[5, 7])[0]
    response = client.post("/v1/reconstruct", json={"what": "shape",
                                                    "vertices": child["vertices"]})
    assert response.status_code == 200, response.text
    phenotype = response.json()["phenotype"]
    assert phenotype["age_years"] < 14 and phenotype["height_m"] < 1.4


def test_training_measures_bodies_as_the_service_does_with_gradients(tiny_shapes):
    import numpy as np

    from model.measure import differentiable_measures, measurements

    vertices = torch.from_numpy(np.array(tiny_shapes.vertices[:4])).requires_grad_(True)
    faces = torch.from_numpy(tiny_shapes.template["faces"]).long()
    waist = torch.from_numpy(tiny_shapes.template["waist_loop"]).long()
    measured = differentiable_measures(vertices, faces, waist)
    expected = measurements(vertices.detach(), faces, waist)
    for column, name in enumerate(("height_m", "mass_kg", "waist_m")):
        torch.testing.assert_close(measured[:, column], expected[name], rtol=1e-4, atol=0)
    measured.sum().backward()
    assert vertices.grad.abs().sum() > 0


def test_draws_pick_from_the_rows_of_a_measured_range_and_those_just_outside_it():
    """A generated body lands near its row's measures: rows up to REACH outside an asked range
    are picked too (the body is kept if it measures inside), so served bodies reach the edges;
    a range that no row meets is still refused."""
    from model.conditions import REACH, reaching_rows

    assert REACH["height_m"] == 0.007
    assert reaching_rows(TABLE, BodyRequest(height_m=(1.59, 1.79))).tolist() == [2, 5, 6]
    assert matching_rows(TABLE, BodyRequest(height_m=(1.585, 1.795))).tolist() == [2, 5, 6]
    assert reaching_rows(TABLE, BodyRequest(height_m=(1.585, 1.795))).tolist() == [2, 3, 4, 5, 6]
    assert reaching_rows(TABLE, DEFAULT_BODY).tolist() == [2, 3, 4, 5, 6]
    with pytest.raises(BodyConditionError):  # 1.80 is within reach, but no row meets it
        reaching_rows(TABLE, BodyRequest(height_m=(1.805, 1.85)))