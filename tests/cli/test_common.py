"""Shared CLI plumbing: JSON output."""

import json
import math

import numpy as np

from lssm_cli.cli.common import print_json


def _strict(text):
    def refuse(constant):
        raise ValueError(f"not JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


def test_print_json_writes_null_for_non_finite_numbers(capsys):
    print_json({"mse": math.nan, "rmse": {"1": math.inf, "5": 0.5}, "arr": np.array([1.0, np.nan, -np.inf]),
                "scalar": np.float32("nan"), "ok": np.int64(3), "items": [(-math.inf, 2)]})
    out = _strict(capsys.readouterr().out)
    assert out == {"mse": None, "rmse": {"1": None, "5": 0.5}, "arr": [1.0, None, None], "scalar": None, "ok": 3,
                   "items": [[None, 2]]}
