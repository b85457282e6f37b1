"""The machines file: named machines without code, and clear messages for bad files."""

import pytest

from machine_interface import ConfigError
from machine_interface.config import get_machine_config, load_machines, make_env


def test_default_is_the_simulated_fermi(monkeypatch):
    monkeypatch.delenv("BEAMTUNE_MACHINES", raising=False)
    machines = load_machines()
    assert list(machines) == ["fermi-sim"]
    assert machines["fermi-sim"].backend == "fermi_sim"


def test_machines_file_from_argument_and_environment(tmp_path, monkeypatch):
    path = tmp_path / "machines.toml"
    path.write_text(
        '[[machines]]\nname = "noisy"\nbackend = "fermi_sim"\nmax_step = 250\n[machines.sim]\nnoise = 0.03\nlag = 0.3\n'
    )
    config = get_machine_config("noisy", path)
    assert config.sim.noise == 0.03 and config.max_step == 250
    env = make_env(config)
    assert env.action_space.high[0] == pytest.approx(250 / 6000)
    monkeypatch.setenv("BEAMTUNE_MACHINES", str(path))
    assert list(load_machines()) == ["noisy"]


def test_unknown_machine_names_the_known_ones():
    with pytest.raises(ConfigError, match="unknown machine 'nope'; known: fermi-sim"):
        get_machine_config("nope")


@pytest.mark.parametrize(
    "text, message",
    [
        ("[[machines]]\nname = 'a'\nbackend = 'fermi_sim'\nhalf_range = -1\n", "half_range"),
        ("[[machines]]\nname = 'a'\nbackend = 'warp_drive'\n", "backend"),
        ("[[machines]]\nname = 'a'\nbackend = 'fermi_sim'\ncolour = 'red'\n", "colour"),
        ("[[machines]]\nname = 'a'\nbackend = 'fermi_sim'\n[machines.sim]\nlag = 1.5\n", "lag"),
        ("[[machines]]\nname = 'a'\nbackend = 'fermi_sim'\nlimits = [[10, 5], [0, 1], [0, 1], [0, 1]]\n", "limits"),
        (
            "[[machines]]\nname = 'a'\nbackend = 'fermi_sim'\n[[machines]]\nname = 'a'\nbackend = 'fermi_sim'\n",
            "unique",
        ),
        ("machines = [\n", "not valid TOML"),
        ("machines = []\n", "machines"),
    ],
)
def test_malformed_files_give_a_clear_message(tmp_path, text, message):
    path = tmp_path / "m.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as excinfo:
        load_machines(path)
    assert str(path) in str(excinfo.value)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_machines(tmp_path / "absent.toml")
