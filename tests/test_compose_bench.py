"""`sar bench compose`'s pure parts, without a container engine: the env file that carries the
demo's world into the containers, and the comparison of their persons with the demo's."""
from __future__ import annotations

from sar_app.bench.compose import compare_persons, env_lines
from sar_app.config import load_config
from sar_app.demo import demo_world_sets


def test_env_file_gives_the_containers_the_demos_world():
    sets = demo_world_sets((60.0, 40.0))
    env = dict(line.split("=", 1) for line in env_lines(sets).splitlines())
    assert "SAR_SIM__WORLD__SCATTER_AREA_M" in env
    assert load_config(env=env).sim.world == load_config(overrides=sets, env={}).sim.world
    # the default area keeps the default world (only the demo's defaults)
    assert not any("scatter_area" in s for s in demo_world_sets((200.0, 150.0)))


def test_compare_persons_with_the_demo():
    reference = {"per_person": [{"truth_xy": [0.0, 0.0], "found": True},
                                {"truth_xy": [20.0, 0.0], "found": True},
                                {"truth_xy": [40.0, 0.0], "found": False}]}
    persons = [{"verified": True, "world_pos": [0.5, 0.0, 0.0]},
               {"verified": True, "world_pos": [0.0, 0.8, 0.0]},     # a second report: no FA
               {"verified": False, "world_pos": [20.0, 0.0, 0.0]},   # not verified: not found
               {"verified": True, "world_pos": [70.0, 0.0, 0.0]}]    # near nobody: a FA
    c = compare_persons(reference, persons, 3.0)
    assert c["found_in_containers"] == [0] and c["found_by_demo"] == [0, 1]
    assert c["false_alarms_in_containers"] == 1 and c["same_as_demo"] is False
    persons[2]["verified"] = True
    assert compare_persons(reference, persons, 3.0)["same_as_demo"] is True
