"""The nodes' parameter tables (sero_ros.nodes.parameters) against what users read and load:
the README's tables (names, defaults, run-time marks) and the shipped params files (known
names, values of the declared type). The nodes declare from the same tables; the process
tests check the declared names against the README too."""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from sero_ros.nodes.parameters import (NODE_PARAMETERS, ParameterSpec, by_name, check_choice, node_parameters,
                                      section_applies)
from sero_ros.tasks import TASK_NAMES, get_task

ROOT = Path(__file__).resolve().parent.parent
README_SECTIONS = {"policy_node": "policy_node", "ood_monitor_node": "ood_monitor_node",
                   "sim_bridge": "sim_bridge_node", "learner_node": "learner_node"}


def readme_rows(section: str) -> dict[str, tuple[str, str]]:
    """name -> (default cell, description cell) of the table under "Parameters of `<section>`"."""
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"Parameters of `{section}`"))
    rows: dict[str, tuple[str, str]] = {}
    for line in lines[start + 1:]:
        if line.startswith("| `"):
            name, default, what = (cell.strip() for cell in line.strip("|").split(" | ", 2))
            rows[name.strip("`")] = (default, what)
        elif rows and not line.startswith("|"):
            break
    return rows


def readme_default(value: object) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, str):
        return f"`{value}`" if value else "`''`"
    if isinstance(value, tuple):
        items = (item or "''" for item in value)
        return f"`[{', '.join(items)}]`"
    return str(value)


@pytest.mark.parametrize("node", list(NODE_PARAMETERS))
def test_the_readme_table_lists_each_parameter_with_its_default_and_run_time_mark(node: str) -> None:
    table = by_name(NODE_PARAMETERS[node])
    rows = readme_rows(README_SECTIONS[node])
    assert set(rows) == set(table), f"README vs table: {set(rows) ^ set(table)}"
    for name, (default, what) in rows.items():
        parameter = table[name]
        if callable(parameter.default):   # per robot: the README says whose
            assert "task" in default or "floating base" in default, (name, default)
        else:
            assert default == readme_default(parameter.default), (name, default)
        assert ("*run time*" in what) == parameter.run_time, (name, what)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_the_shipped_params_files_name_known_parameters_with_values_of_their_type(task: str) -> None:
    sections = yaml.safe_load((ROOT / "params" / f"{task}.yaml").read_text())
    # keyed /**/<node>: a namespaced stack (-r __ns:=/robot1) gets them too
    assert set(sections) == {f"/**/{node}" for node in NODE_PARAMETERS}
    spec = get_task(task).spec
    for key, section in sections.items():
        node = key.removeprefix("/**/")
        table = by_name(NODE_PARAMETERS[node])
        for name, value in section["ros__parameters"].items():
            assert name in table, f"params/{task}.yaml: {node} has no parameter {name!r}"
            kind = type(table[name].default_for(spec))
            assert type(value) is kind, f"params/{task}.yaml: {node}.{name} is {value!r}, not {kind.__name__}"
            assert check_choice(table, name, value) is None
            low_high = table[name].value_range
            if low_high is not None:
                assert low_high[0] <= value <= low_high[1], (node, name, value)
        assert section["ros__parameters"]["task"] == task


def test_per_robot_defaults_come_from_the_task() -> None:
    table = by_name(NODE_PARAMETERS["policy_node"])
    ant, cheetah = get_task("ant").spec, get_task("half_cheetah").spec
    assert table["own_criterion_epsilon"].default_for(ant) == 0.3
    assert table["own_criterion_epsilon"].default_for(cheetah) == 0.4
    assert table["aux_coef"].default_for(ant) == ant.aux_coef
    assert by_name(NODE_PARAMETERS["sim_bridge"])["rate_hz"].default_for(get_task("hopper").spec) == 125.0


def test_every_table_starts_with_task_and_names_each_parameter_once() -> None:
    for node, parameters in NODE_PARAMETERS.items():
        names = [parameter.name for parameter in parameters]
        assert names[0] == "task" and len(names) == len(set(names)), node
        for parameter in parameters:
            assert isinstance(parameter, ParameterSpec) and parameter.description, (node, parameter.name)


def test_a_choice_outside_the_list_is_refused_with_the_allowed_values() -> None:
    table = by_name(NODE_PARAMETERS["policy_node"])
    assert check_choice(table, "criterion", "own") is None
    assert check_choice(table, "criterion", "mine") == "criterion must be one of explicit, own, got 'mine'"
    assert check_choice(table, "batch_size", 3) is None   # no choices


@pytest.mark.parametrize("section, node, applies", [
    # as rcl (rclpy's parameter overrides) took them, measured with the PyPI wheels of Jazzy
    ("policy_node", "/policy_node", True), ("policy_node", "/robot1/policy_node", False),
    ("/**/policy_node", "/policy_node", True), ("/**/policy_node", "/robot1/policy_node", True),
    ("/**/policy_node", "/a/b/policy_node", True), ("/*/policy_node", "/policy_node", False),
    ("/*/policy_node", "/robot1/policy_node", True), ("/*/policy_node", "/a/b/policy_node", False),
    ("robot1/policy_node", "/robot1/policy_node", True), ("/robot1/**", "/robot1/policy_node", True),
    ("/robot1/**", "/a/b/policy_node", False), ("**", "/a/b/policy_node", True),
    ("/**", "/policy_node", True), ("/**/policy_*", "/policy_node", False),
    ("/robot1/policy_node/", "/robot1/policy_node", False), ("/**/policy_node", "/robot1/sim_bridge", False),
])
def test_a_params_file_section_applies_to_the_nodes_rcl_gives_it_to(section: str, node: str, applies: bool) -> None:
    assert section_applies(section, node) is applies


def test_node_parameters_reads_the_sections_that_apply_in_file_order(tmp_path: Path) -> None:
    path = tmp_path / "p.yaml"
    path.write_text("/**:\n  ros__parameters: {seed: 1, task: ant}\n"
                    "/robot1/policy_node:\n  ros__parameters: {seed: 2}\n"
                    "policy_node:\n  ros__parameters: {seed: 3}\n")
    assert node_parameters(path, "/robot1/policy_node") == {"seed": 2, "task": "ant"}
    assert node_parameters(path, "/policy_node") == {"seed": 3, "task": "ant"}
    assert node_parameters(path, "/robot2/sim_bridge") == {"seed": 1, "task": "ant"}
