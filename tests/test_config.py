"""The machines file: named machines without code, and clear messages for bad files."""

import pytest

from machine_interface import ConfigError
from machine_interface.config import get_machine_config, load_machines, make_env


def test_default_is_the_simulated_fermi(monkeypatch):
    monkeypatch.delenv("BEAMTUNE_MACHINES", raising=False)
    machines = load_machines()
    assert list(machines) == ["fermi-sim", "fermi-2020-twin", "fermi-twin-day", "fermi-twin-month", "fermi-sim-day"]
    assert machines["fermi-sim"].backend == "fermi_sim"
    assert machines["fermi-2020-twin"].backend == "fermi_twin"
    # the drifting entries (machine_interface.drift): the twin with each regime, the simulator with the day's
    assert [machines[n].twin.drift_regime for n in ("fermi-twin-day", "fermi-twin-month")] == ["day", "month"]
    assert machines["fermi-sim-day"].sim.drift_regime == "day"
    assert machines["fermi-2020-twin"].twin.drift_regime == machines["fermi-sim"].sim.drift_regime == "none"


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
    with pytest.raises(ConfigError, match="unknown machine 'nope'; known: fermi-2020-twin, fermi-sim"):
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


def test_safety_settings_are_one_table(tmp_path):
    """`[machines.safety]` is the SafetyPolicy itself (declared once, in machine_interface.safety); the older
    top-level keys are moved into it; a key given twice is refused; a simulator's own defaults fill the rest."""
    from machine_interface.machine_config import MachineConfigBase
    from machine_interface.safety import SafetyPolicy

    assert set(MachineConfigBase.model_fields) & set(SafetyPolicy.model_fields) == {"success"}  # [machines.success]
    path = tmp_path / "machines.toml"
    path.write_text(
        '[[machines]]\nname = "nested"\nbackend = "fermi_sim"\n[machines.safety]\non_abort = "hold"\nfloor = 0.3\n'
        '[[machines]]\nname = "flat"\nbackend = "fermi_sim"\non_abort = "go_to_best"\nreadback_retries = 2\n'
    )
    machines = load_machines(path)
    nested, flat = machines["nested"].safety_policy(), machines["flat"].safety_policy()
    assert (nested.on_abort, nested.floor, nested.readback_retries, nested.beam_poll_s) == ("hold", 0.3, 0, 0.0)
    assert (flat.on_abort, flat.readback_retries) == ("go_to_best", 2)
    assert make_env(machines["nested"]).machine.policy.on_abort == "hold"
    path.write_text('[[machines]]\nname = "twice"\nbackend = "fermi_sim"\nfloor = 0.1\n'
                    '[machines.safety]\nfloor = 0.2\n')
    with pytest.raises(ConfigError, match="'floor' is given twice"):
        load_machines(path)
    path.write_text('[[machines]]\nname = "x"\nbackend = "fermi_sim"\n[machines.safety]\nbeam_poll = 1\n')
    with pytest.raises(ConfigError, match=r"safety\.beam_poll"):
        load_machines(path)


def test_the_example_machines_file_is_valid():
    from pathlib import Path

    machines = load_machines(Path(__file__).resolve().parents[1] / "machines.example.toml")
    tango = machines["fermi-tango"]
    assert tango.safety.floor == 0.2 and tango.timeout_s == 3.0  # type: ignore[union-attr]
    assert tango.safety_policy().beam_settle_s == 60.0  # the beam's settle time joins the policy


def test_the_adapters_configs_live_beside_them_without_an_import_circle():
    """tango_backend and epics_backend define their machines-file entries and import the shared keys, not the
    registry; importing one loads neither the registry nor PyTango/caproto."""
    import subprocess
    import sys

    code = ("import sys, machine_interface.tango_backend as t, machine_interface.epics_backend as e; "
            "assert 'machine_interface.config' not in sys.modules, 'the registry was imported'; "
            "assert 'tango' not in sys.modules and 'caproto' not in sys.modules; "
            "assert t.TangoConfig.model_fields['backend'].default == 'tango'")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    from machine_interface.config import EpicsConfig, TangoConfig
    from machine_interface.epics_backend import EpicsConfig as Beside
    from machine_interface.tango_backend import TangoConfig as TangoBeside

    assert EpicsConfig is Beside and TangoConfig is TangoBeside
