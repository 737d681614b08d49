"""The plug-in registry: entry points, the factories and option conversion."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest

from robots.cursor2d.backend import Cursor2D
from robots.cursor2d.config import Cursor2DConfig
from robots.scripted.device import ScriptedDevice
from robots.sim_operator.device import SimOperatorDevice
from teleop_core import plugins


@dataclass(frozen=True)
class Options:
    count: int = 1
    rate_hz: float = 100.0
    verbose: bool = False
    sizes: tuple[float, ...] = ()
    path: Path = Path("a.csv")
    limit: float | None = None
    name: str = "x"
    internal: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if self.count < 0:
            raise ValueError(f"Options.count must be ≥ 0, got {self.count}")


def test_entry_points_list_the_bundled_plugins() -> None:
    assert "cursor2d" in plugins.installed(plugins.FOLLOWERS)
    assert {"sim-operator", "scripted"} <= set(plugins.installed(plugins.LEADERS))
    assert plugins.installed(plugins.LEADERS) == sorted(plugins.installed(plugins.LEADERS))
    assert plugins.installed("telescale.nothing") == []


def test_load_returns_the_class() -> None:
    assert plugins.load(plugins.FOLLOWERS, "cursor2d") is Cursor2D
    assert plugins.load(plugins.LEADERS, "scripted") is ScriptedDevice
    assert plugins.load(plugins.LEADERS, "sim-operator") is SimOperatorDevice


@pytest.mark.parametrize(("group", "kind"), [(plugins.FOLLOWERS, "follower"), (plugins.LEADERS, "leader")])
def test_unknown_name_lists_the_installed_ones(group: str, kind: str) -> None:
    with pytest.raises(ValueError, match=f"unknown {kind} 'psm-warp'; installed: ") as info:
        plugins.load(group, "psm-warp")
    for name in plugins.installed(group):
        assert name in str(info.value)


def test_parse_options() -> None:
    assert plugins.parse_options(None) == {}
    assert plugins.parse_options({"a": 1}) == {"a": 1}
    parsed = plugins.parse_options(["rate-hz=250", " count = 3 ", "path=a=b.csv", "limit="])
    assert parsed == {"rate_hz": "250", "count": "3", "path": "a=b.csv", "limit": ""}
    with pytest.raises(ValueError, match="KEY=VALUE, got 'verbose'"):
        plugins.parse_options(["verbose"])


def test_make_config_converts_strings_to_the_field_types() -> None:
    config = plugins.make_config(
        Options,
        {
            "count": "3",
            "rate_hz": "2.5e2",
            "verbose": "Yes",
            "sizes": "1,2.5,",
            "path": "data/t.csv",
            "limit": "0.5",
            "name": "abc",
        },
    )
    assert config == Options(3, 250.0, True, (1.0, 2.5), Path("data/t.csv"), 0.5, "abc")
    assert isinstance(config.count, int) and isinstance(config.rate_hz, float)


@pytest.mark.parametrize(
    ("text", "value"), [("1", True), ("true", True), ("0", False), ("FALSE", False), ("no", False)]
)
def test_bool_spellings(text: str, value: bool) -> None:
    assert plugins.make_config(Options, {"verbose": text}).verbose is value


@pytest.mark.parametrize("text", ["", "none", "None"])
def test_optional_none(text: str) -> None:
    assert plugins.make_config(Options, {"limit": text}).limit is None


def test_toml_values_pass_through_unconverted() -> None:
    config = plugins.make_config(Options, {"count": 4, "verbose": True, "sizes": (1.0,), "limit": None})
    assert (config.count, config.verbose, config.sizes, config.limit) == (4, True, (1.0,), None)


def test_no_options_gives_the_defaults() -> None:
    assert plugins.make_config(Options, {}) == Options()


def test_unknown_option_lists_the_options() -> None:
    with pytest.raises(
        ValueError, match=r"Options has no option \['colour', 'internal'\]; options: count, "
    ) as info:
        plugins.make_config(Options, {"colour": "red", "internal": "1", "count": "1"})
    assert "internal" not in str(info.value).split("options: ")[1]


@pytest.mark.parametrize(
    ("key", "text"),
    [
        ("count", "1.5"),
        ("count", "many"),
        ("rate_hz", "fast"),
        ("verbose", "maybe"),
        ("sizes", "1,x"),
        ("limit", "lots"),
    ],
)
def test_bad_values_name_the_option_and_value(key: str, text: str) -> None:
    with pytest.raises(ValueError, match=f"^Options.{key}: cannot use {text!r} as "):
        plugins.make_config(Options, {key: text})


def test_unsupported_field_type_is_an_error() -> None:
    @dataclass(frozen=True)
    class Odd:
        table: dict = field(default_factory=dict)

    with pytest.raises(ValueError, match=r"Odd\.table: cannot use"):
        plugins.make_config(Odd, {"table": "a"})


def test_the_configs_own_validation_comes_through() -> None:
    with pytest.raises(ValueError, match=r"Options\.count must be ≥ 0, got -1"):
        plugins.make_config(Options, {"count": "-1"})


def test_make_follower_builds_the_backend_from_string_options() -> None:
    backend = plugins.make_follower("cursor2d", {"trials": "3", "ring_diameter_px": "200", "seed": "4"})
    assert isinstance(backend, Cursor2D)
    assert backend.config == Cursor2DConfig(trials=3, ring_diameter_px=200.0, seed=4)
    assert str(backend) == "cursor2d Cursor2D"


def test_make_follower_rejects_an_invalid_config() -> None:
    with pytest.raises(ValueError, match="trials must be ≥ 0"):
        plugins.make_follower("cursor2d", {"trials": "-1"})


def test_make_leader_builds_the_device(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    path.write_text("t_s,x,y\n0,0,0\n1,10,0\n")
    device = plugins.make_leader("scripted", plugins.parse_options([f"path={path}", "rate-hz=100", "loop=1"]))
    assert isinstance(device, ScriptedDevice)
    assert device.config.path == path and device.config.rate_hz == 100.0 and device.config.loop
    assert device.rate_hz == 100.0
    assert isinstance(plugins.make_leader("sim-operator", {"seed": "2"}), SimOperatorDevice)


def test_make_leader_unknown() -> None:
    with pytest.raises(ValueError, match="unknown leader 'joystick'"):
        plugins.make_leader("joystick", {})
