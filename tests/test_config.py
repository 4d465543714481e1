"""Configuration: documented, validated, refused with the key named."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from companion.config import Config, ConfigError, config_from_dict, load_config, render_toml

ROOT = Path(__file__).resolve().parent.parent


def test_shipped_file_is_the_documented_defaults() -> None:
    assert (ROOT / "config" / "companion.toml").read_text() == render_toml()
    assert load_config(ROOT / "config" / "companion.toml") == Config()


def test_every_field_documents_unit_range_and_meaning() -> None:
    text = render_toml()
    for section in Config.model_fields:
        sub = getattr(Config(), section)
        if not hasattr(type(sub), "model_fields"):
            continue
        for name, info in type(sub).model_fields.items():
            assert info.description, f"{section}.{name} has no description"
            assert f"\n{name} = " in text


def test_thesis_parameters_are_the_defaults() -> None:
    c = Config()
    assert (c.teach.fine_step_m, c.teach.fine_until_m, c.teach.coarse_step_m, c.teach.top_m) == (0.1, 2.0, 0.25, 7.5)
    assert c.control.hold_height_m == 1.0
    assert c.vision.consensus_floor == 0.30


def test_the_thesis_configuration_keeps_the_thesis_floor_and_gain() -> None:
    from companion.config import load_config

    t = load_config("thesis")
    assert t.vision.consensus_floor == 0.30 and t.control.kp == 1.0


@pytest.mark.parametrize(("doc", "key", "why"), [
    ({"vision": {"orb_features": -1}}, "vision.orb_features", "greater than or equal"),
    ({"vision": {"bogus": 1}}, "vision.bogus", "unknown key"),
    ({"nonsense": {}}, "nonsense", "unknown key"),
    ({"control": {"kp": "fast"}}, "control.kp", "valid number"),
    ({"control": {"kp": float("nan")}}, "control.kp", "finite"),
    ({"safety": {"fallback_mode": "CRASH"}}, "safety.fallback_mode", "LAND"),
    ({"teach": {"fine_until_m": 9.0}}, "fine_until_m", "must not exceed"),
    # strict: no conversion from strings, nor to bools, nor float -> int
    ({"control": {"kp": "1.5"}}, "control.kp", "valid number, got a string"),
    ({"mqtt": {"port": "1883"}}, "mqtt.port", "valid integer, got a string"),
    ({"vision": {"orb_features": 600.0}}, "vision.orb_features", "valid integer, got a float"),
    ({"mqtt": {"tls": "true"}}, "mqtt.tls", "valid boolean, got a string"),
    ({"mqtt": {"enabled": 1}}, "mqtt.enabled", "valid boolean, got an integer"),
    ({"vehicle": {"configure_rates": "yes"}}, "vehicle.configure_rates", "valid boolean"),
    ({"control": {"kp": True}}, "control.kp", "valid number, got a boolean"),
    ({"camera": {"source": 0}}, "camera.source", "valid string, got an integer"),
    ({"schema_version": "1"}, "schema_version", "valid integer"),
])
def test_bad_values_are_refused_naming_the_key(doc: dict, key: str, why: str) -> None:
    with pytest.raises(ConfigError) as e:
        config_from_dict(doc, "test.toml")
    assert key in str(e.value) and why in str(e.value)


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[vision\norb = ")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_check_config_cli(tmp_path: Path) -> None:
    good = subprocess.run([sys.executable, "-m", "companion.cli", "check-config", str(ROOT / "config" / "companion.toml")],
                          capture_output=True, text=True, check=False)
    assert good.returncode == 0 and "[vision]" in good.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text("[control]\nkp = -3\nwat = 1\n")
    r = subprocess.run([sys.executable, "-m", "companion.cli", "check-config", str(bad)], capture_output=True, text=True,
                       check=False)
    assert r.returncode == 1 and "control.kp" in r.stderr and "control.wat: unknown key" in r.stderr


def test_strict_types_in_a_toml_file(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text('[control]\nkp = "1.5"\n[mqtt]\nport = "1883"\npassword = 12345678\n')
    with pytest.raises(ConfigError) as e:
        load_config(f)
    msg = str(e.value)
    assert "control.kp: Input should be a valid number" in msg and "mqtt.port: Input should be a valid integer" in msg
    assert "12345678" not in msg and "1883" not in msg  # the type is named, never the value
    # an integer for a float key is normal TOML and stays accepted, as a float
    f.write_text("[control]\nkp = 1\n[camera]\nfps = 20\n")
    cfg = load_config(f)
    assert cfg.control.kp == 1.0 and isinstance(cfg.control.kp, float) and isinstance(cfg.camera.fps, float)


def test_check_config_redacts_secrets(tmp_path: Path) -> None:
    pw_file = tmp_path / "mqtt.pw"
    pw_file.write_text("filepassword42\n")
    cfg = tmp_path / "c.toml"
    cfg.write_text('[mqtt]\npassword = "hunter2-secret"\n'
                   f'password_file = "{pw_file}"\n'
                   'host = "broker.local"\n'
                   '[vehicle]\nurl = "tcpout://pilot:urlpass77@10.1.2.3:5760"\n'
                   '[camera]\nsource = "rtspsrc location=rtsp://cam:campass@10.1.2.4/s ! decodebin ! appsink"\n')
    r = subprocess.run([sys.executable, "-m", "companion.cli", "check-config", str(cfg)], capture_output=True,
                       text=True, check=False)
    assert r.returncode == 0, r.stderr
    out = r.stdout + r.stderr
    for secret in ("hunter2-secret", "filepassword42", "urlpass77", "campass"):
        assert secret not in out, secret
    assert 'password = "***"' in out
    assert 'url = "tcpout://pilot:***@10.1.2.3:5760"' in out  # what is not secret stays readable
    assert "rtsp://cam:***@10.1.2.4/s" in out and f'password_file = "{pw_file}"' in out
