"""Each setting is declared once: every DiskConfig field is a flag of ``disk rollout`` and of
``disk-client rollout`` (with its choices, limits and default in the help), a Triton request
parameter and a property of the OpenAPI document; every service setting is a flag of ``disk serve``
with its help, default and environment variable; the limits are the models' (one formatter names
the flag)."""

import argparse
import typing

import pytest

from disk.cli import build_parser as disk_parser
from disk.cli import main as disk_main
from disk.gateway.app import create_app
from disk.gateway.backends import Backend
from disk.settings import Settings
from disk_client.cli import build_parser as client_parser
from disk_client.flags import field_name, flag_of
from disk_client.protocol import POLICY_SETTINGS, DiskConfig, RolloutRequest


def sub(parser, name) -> argparse.ArgumentParser:
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[name]


def options(parser) -> dict:
    return {s: a for a in parser._actions for s in a.option_strings}


@pytest.mark.parametrize("parser", [sub(disk_parser(), "rollout"), sub(client_parser(), "rollout")],
                         ids=["disk rollout", "disk-client rollout"])
def test_every_disk_setting_is_a_flag_of_both_command_lines(parser):
    opts = options(parser)
    for name, f in DiskConfig.model_fields.items():
        a = opts[flag_of(field_name(DiskConfig, name))]
        assert a.dest == name and "default" in a.help and f.description.split(" ")[0] in a.help, name
        ann = typing.get_args(f.annotation) if typing.get_origin(f.annotation) is typing.Literal else None
        assert a.choices == (list(ann) if ann else None), name
        if any(hasattr(m, "ge") for m in f.metadata):
            assert ">=" in a.help, name


def test_every_disk_setting_is_in_the_openapi_document_and_a_triton_parameter():
    class Idle(Backend):
        name, sessions = "idle", None

    api = create_app(Idle(), Settings()).openapi()
    props = api["components"]["schemas"]["DiskConfig"]["properties"]
    assert set(props) == {field_name(DiskConfig, n) for n in DiskConfig.model_fields}
    for name, f in DiskConfig.model_fields.items():
        assert props[field_name(DiskConfig, name)].get("description") == f.description, name
        # Triton's flat parameters: each setting by its wire name (floats as decimal strings)
        value = f.default if f.default is not None else 2
        flat = {field_name(DiskConfig, name): repr(value) if isinstance(value, float) else value}
        if name in POLICY_SETTINGS:  # a setting of some policies only: with the first that takes it
            flat["policy"] = POLICY_SETTINGS[name][0]
        assert getattr(RolloutRequest.from_flat(flat).disk, name) == value, name


def test_disk_serve_has_every_service_setting_with_help_default_and_env(capsys):
    opts = options(sub(disk_parser(), "serve"))
    renamed = {"triton_urls": "--triton-url", "api_keys": "--api-key"}
    for name, f in Settings.model_fields.items():
        a = opts[renamed.get(name, flag_of(name))]
        assert f.description in a.help.replace("%%", "%") and "default:" in a.help, name
        assert f"env DISK_{name.upper()}" in a.help, name
    with pytest.raises(SystemExit):
        disk_main(["serve", "--help"])
    assert "env DISK_SSE_PING_S" in capsys.readouterr().out


@pytest.mark.parametrize("argv, needle", [
    (["rollout", "--steps", "1", "--seed", "0", "--out", "x", "--theta", "-1"], "--theta: Input should be greater than or equal to 0"),
    (["rollout", "--steps", "0", "--seed", "0", "--out", "x"], "--steps: Input should be greater than or equal to 1"),
    (["rollout", "--steps", "1", "--seed", "0", "--out", "x", "--batch", "100000"], "--batch: must be <= 16 (max_batch)"),
    (["serve", "--port", "0"], "--port: Input should be greater than or equal to 1"),
    (["serve", "--max-concurrency", "0"], "--max-concurrency: Input should be greater than or equal to 1"),
])
def test_limits_are_the_models_named_by_flag(capsys, monkeypatch, argv, needle):
    monkeypatch.delenv("DISK_MAX_BATCH", raising=False)
    with pytest.raises(SystemExit) as e:
        disk_main(argv)
    assert e.value.code == 2 and needle in capsys.readouterr().err
