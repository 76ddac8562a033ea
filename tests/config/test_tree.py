"""The ``--set section.field=value`` parser and the preset registry."""

import ast
from pathlib import Path
from typing import Literal, Optional

import pytest
from pydantic import BaseModel, ConfigDict, Field

from lssm_cli.config import tree
from lssm_cli.config.presets import ENV_PRESET_OF, ENV_PRESETS, MBAC_PRESETS, env_preset_values
from lssm_cli.errors import UsageError

ROOT = Path(__file__).resolve().parents[2]


class Inner(BaseModel):
    model_config = ConfigDict(extra="forbid")

    depth: int = Field(1, ge=1, description="A nested setting.")


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    n: int = Field(1, ge=1, description="A count.")
    rate: float = Field(0.5, gt=0, description="A rate.")
    on: bool = Field(False, description="A switch.")
    name: str = Field("a", description="Any text.")
    choice: Literal["x", "y"] = Field("x", description="A choice.")
    widths: list[int] = Field([8], description="A list.")
    weights: dict[str, float] = Field({}, description="A dict.")
    path: Optional[str] = Field(None, description="May be empty.")
    inner: Inner = Inner()


TREE = {"s": Section, "kind": Section.model_fields["name"], "some": {"n": Section.model_fields["n"]}}


def test_values_are_read_by_the_fields_type():
    got = tree.parse(["s.n=3", "s.rate=1e-3", "s.on=false", "s.name=[not json]", "s.choice=y", "s.widths=[32, 32]",
                      's.weights={"a": 1}', "s.path=null", "kind=rssm", "some.n=4"], TREE)
    assert got == {"s": {"n": 3, "rate": 0.001, "on": False, "name": "[not json]", "choice": "y", "widths": [32, 32],
                         "weights": {"a": 1.0}, "path": None}, "kind": "rssm", "some": {"n": 4}}
    assert tree.parse(['s.name="quoted"', "s.path=x.yaml", "s.on=1"], TREE)["s"] == {"name": '"quoted"', "path": "x.yaml", "on": True}


def test_nested_paths_and_later_assignments_win():
    got = tree.parse(["s.inner.depth=3", "s.n=2", "s.n=5"], TREE)
    assert got == {"s": {"inner": {"depth": 3}, "n": 5}}
    assert tree.merge({"s": {"n": 1, "rate": 2.0}}, got) == {"s": {"n": 5, "rate": 2.0, "inner": {"depth": 3}}}
    assert tree.flatten({"s": {"inner": {"depth": 3}, "n": 5}, "kind": "a"}) == {"s.inner.depth": 3, "s.n": 5, "kind": "a"}


@pytest.mark.parametrize("item, message", [
    ("s.n=0", "--set s.n=0: Input should be greater than or equal to 1"),
    ("s.n=three", "--set s.n=three: Input should be a valid integer"),
    ("s.rate=nan", "--set s.rate=nan: Input should be a finite number"),
    ("s.on=maybe", "--set s.on=maybe: Input should be a valid boolean"),
    ("s.choice=z", "--set s.choice=z: Input should be 'x' or 'y'"),
    ("s.widths=32,32", "--set s.widths=32,32: Invalid JSON"),
    ("s.widths=[1, \"a\"]", "--set s.widths=[1, \"a\"]: Input should be a valid integer"),
    ("s.nope=1", "--set s.nope: s has no setting 'nope' (known: n, rate, on, name, choice, widths, weights, path, inner)"),
    ("t.n=1", "--set t.n: no section or setting 't' (known: s, kind, some)"),
    ("s.n.deeper=1", "--set s.n.deeper: s.n is a setting, not a section"),
    ("s.inner=3", "--set s.inner: a section, not a setting"),
    ("s=3", "--set s: a section, not a setting"),
    ("s.n", "--set must look like section.field=value, got 's.n'"),
    ("=3", "--set must look like section.field=value"),
])
def test_errors_are_one_line_and_name_the_path(item, message):
    with pytest.raises(UsageError) as e:
        tree.parse([item], TREE)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_old_spellings_are_rewritten_with_a_warning_naming_the_new_one():
    said = []

    def legacy(key, value):
        if key == "bundle":
            return [(f"s.{k}", v) for k, v in value.items()]
        return [(f"s.{key}", value)] if "." not in key else None

    got = tree.parse(["n=3", 'bundle={"widths": [4, 4], "name": "b"}', 's.rate=2', 'name="quoted"'], TREE, legacy, said.append)
    assert got == {"s": {"n": 3, "widths": [4, 4], "name": "quoted", "rate": 2.0}}  # old values were JSON where they parsed
    assert said == ["--set n=3 is deprecated; use --set s.n=3",
                    "--set bundle={\"widths\": [4, 4], \"name\": \"b\"} is deprecated; use --set 's.widths=[4, 4]' --set s.name=b",
                    "--set name=\"quoted\" is deprecated; use --set s.name=quoted"]
    with pytest.raises(UsageError, match="--set s.n=0: Input should be greater"):
        tree.parse(["n=0"], TREE, legacy)
    with pytest.raises(UsageError, match="no section or setting 'x.y'|no section or setting 'x'"):
        tree.parse(["x.y=1"], TREE, legacy)


def test_peek_reads_the_setting_that_shapes_the_tree():
    items = tree.assignments(["kind=a", "s.n=2", "kind=b"], TREE)
    assert tree.peek(items, "kind", Section.model_fields["name"]) == "b"
    assert tree.peek(items, "s.rate", Section.model_fields["rate"]) is None


def test_the_drone_preset_is_chosen_by_env_id_in_one_place():
    from lssm_cli.control.settings import resolve_params
    from lssm_cli.envs import DRONE_SIM_ID, _ENTRY_POINTS

    assert set(ENV_PRESET_OF) <= set(_ENTRY_POINTS) and set(ENV_PRESET_OF.values()) <= set(ENV_PRESETS)
    assert ENV_PRESET_OF[DRONE_SIM_ID] == "drone"
    drone = resolve_params("small", {}, env_id=DRONE_SIM_ID)
    panda = resolve_params("small", {}, env_id="lssm/PandaReach-v0")
    assert (drone.horizon, drone.prev_actions, drone.ramp, drone.action_range, drone.batch_size) == (10, 2, 8, "data", 128)
    assert (panda.horizon, panda.gamma, panda.reward, panda.prev_actions, panda.batch_size, panda.action_weight) == (10, 0.99, "decoded", 0, 64, 0.25)
    assert panda.hindsight_goals == 0.5 and panda.state_cost == "squared"
    assert env_preset_values(None, "mbac") == {}
    assert resolve_params("small", {"horizon": 3}, env_id=DRONE_SIM_ID).horizon == 3  # overrides win over the env's preset
    assert resolve_params("thesis", {}).horizon == 10 and MBAC_PRESETS["small"]["horizon"] == 5


def _keyword_definitions(name: str) -> list[str]:
    """Where the package defines a value for ``name``: an annotated ``name: ... = ...`` (a
    field) or a literal value under a ``"name"`` key or ``name=`` keyword of a dict."""
    found = []
    for path in sorted((ROOT / "lssm_cli").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.target.id == name:
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
            if isinstance(node, ast.Dict) and any(isinstance(k, ast.Constant) and k.value == name and isinstance(v, ast.Constant)
                                                  for k, v in zip(node.keys, node.values)):
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
            if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "dict" and any(
                    k.arg == name and isinstance(k.value, ast.Constant) for k in node.keywords):
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    return found


def test_horizon_and_critic_are_defined_once_plus_preset_values():
    """One field each (MBACParams), preset values only in the registry: not an env's class
    attribute, a loop setting or a CLI default any more."""
    horizon = _keyword_definitions("horizon")
    others = ("explore", "control/planner.py")  # the empowerment horizon, the run-time planner's own
    assert [p.split(":")[0] for p in horizon if not any(o in p for o in others)] == [
        "lssm_cli/config/presets.py", "lssm_cli/config/presets.py", "lssm_cli/config/presets.py", "lssm_cli/control/settings.py"], horizon
    critic = _keyword_definitions("critic")
    assert [p.split(":")[0] for p in critic] == ["lssm_cli/control/settings.py"], critic
