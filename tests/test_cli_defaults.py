"""Every CLI option that fills a stage-config field has that field's default: the default is
one fact, kept in the config (stages/configs.py), and the CLI reads it from there. A literal
restated in cli/*.py that differs from its field fails here."""
from __future__ import annotations

import dataclasses
import importlib

import pytest
import typer

from cli.app import load_commands

# command (as typed) -> the stage config it fills ("module:Class")
CONFIGS = {
    "toy": "stages.toy:ToyConfig",
    "ingest": "stages.ingest:IngestConfig",
    "fit-source": "stages.fit_source:FitSourceConfig",
    "train": "stages.train:TrainRunConfig",
    "evaluate": "stages.evaluate:EvalConfig",
    "report": "stages.report:ReportConfig",
    "demo": "stages.demo:DemoConfig",
    "datasize": "stages.datasize:DataSizeConfig",
    "grasp-study": "stages.grasp_study:GraspStudyConfig",
    "export lerobot": "stages.export:ExportConfig",
    "grasp-data procedural": "stages.grasp_data:GraspDataConfig",
    "grasp-data acronym": "stages.grasp_data:GraspDataConfig",
}
# commands that fill no config
NO_CONFIG = {"view", "datasets show", "datasets verify"}

# option (parameter name) -> field, where the names differ
RENAMED = {
    "evaluate": {"threads": "torch_threads", "split": "splits"},
    "export lerobot": {"name": "dataset", "data_file_size_mb": "data_files_size_in_mb"},
}
# options that fill no field of the config (or fill it through a function of several options)
NOT_FIELDS = {
    "toy": {"no_ddim"},         # ddim = not --no-ddim: checked on its own below
}
# `bridger toy`: an option left out (None) takes the --preset's value (ToyConfig.from_preset),
# so None is the CLI's default for every field a preset or the config sets.
PRESET_OPTIONS = {"toy": {"targets", "sources", "interpolants", "gamma_scales", "eps_scale", "steps", "seeds",
                          "train_steps", "n_samples", "sampler", "velocity", "score", "coupling", "fig_steps",
                          "hidden", "fourier_scale", "batch_size", "threads", "workers"}}
# Disagreements kept on purpose: (command, option) -> why. Keep this short, and say so in the
# README's "The command line" if a user would be surprised.
KEPT = {
    # ACRONYM objects stay in split 'train' unless asked (write_acronym_dataset's default too);
    # 0.2 is the procedural objects'. Named: stages.configs.ACRONYM_TEST_FRACTION.
    ("grasp-data acronym", "test_fraction"): "stages.configs.ACRONYM_TEST_FRACTION",
}


def _commands():
    root = typer.main.get_command(load_commands())
    out = {}

    def walk(cmd, path):
        if hasattr(cmd, "commands"):
            for name, sub in cmd.commands.items():
                walk(sub, path + [name])
        else:
            out[" ".join(path)] = cmd
    walk(root, [])
    return out


COMMANDS = _commands()


def _config(command: str):
    module, cls = CONFIGS[command].split(":")
    return getattr(importlib.import_module(module), cls)


def _field_default(field: dataclasses.Field):
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return dataclasses.MISSING


def _as_field(value, field_value):
    """The CLI's default as the stage sees it: a comma list of a tuple or list field is split
    (and its items typed as the field's), everything else is compared as it is."""
    if isinstance(value, str) and isinstance(field_value, (tuple, list)) and not isinstance(field_value, str):
        kind = type(field_value[0]) if field_value else str
        return type(field_value)(kind(p.strip()) for p in value.split(",") if p.strip())
    return value


def test_every_command_is_mapped():
    assert set(COMMANDS) - {"root"} == set(CONFIGS) | NO_CONFIG


@pytest.mark.parametrize("command", sorted(CONFIGS))
def test_cli_defaults_are_the_config_defaults(command):
    fields = {f.name: f for f in dataclasses.fields(_config(command))}
    renamed, skip = RENAMED.get(command, {}), NOT_FIELDS.get(command, set())
    wrong = []
    for param in COMMANDS[command].params:
        if param.name in skip:
            continue
        name = renamed.get(param.name, param.name)
        assert name in fields, f"bridger {command} --{param.name}: no field {name!r} in {CONFIGS[command]}"
        want = _field_default(fields[name])
        if param.required:      # the CLI asks for it (a config field may still have a default)
            continue
        assert want is not dataclasses.MISSING, \
            f"bridger {command} --{param.name}: a CLI default for a field that has none"
        got = _as_field(param.default, want)
        if param.default is None and param.name in PRESET_OPTIONS.get(command, set()):
            continue
        if got != want or type(got) is not type(want) and not isinstance(got, (int, float)):
            if (command, param.name) not in KEPT:
                wrong.append(f"--{param.name.replace('_', '-')}: CLI {param.default!r}, {CONFIGS[command]}.{name} {want!r}")
    assert not wrong, f"bridger {command}: " + "; ".join(wrong)


def test_toy_ddim_follows_the_config():
    no_ddim = next(p for p in COMMANDS["toy"].params if p.name == "no_ddim")
    assert no_ddim.default is (not _config("toy").ddim)


def test_the_exception_list_is_still_needed():
    """An entry of KEPT whose two values agree again is stale: remove it."""
    for command, option in KEPT:
        param = next(p for p in COMMANDS[command].params if p.name == option)
        field = {f.name: f for f in dataclasses.fields(_config(command))}[RENAMED.get(command, {}).get(option, option)]
        assert _as_field(param.default, _field_default(field)) != _field_default(field), (command, option)


def test_light_copies_of_heavy_defaults_agree():
    """stages/configs.py may not import torch or pyarrow, so it restates these two; they agree."""
    from pipeline.data.lerobot import DEFAULT_DATA_FILE_SIZE_IN_MB
    from pipeline.sources.cvae import CvaeTrainConfig
    from stages.configs import ExportConfig, FitSourceConfig

    assert FitSourceConfig.beta == CvaeTrainConfig.beta
    assert ExportConfig.data_files_size_in_mb == DEFAULT_DATA_FILE_SIZE_IN_MB


def test_a_restated_literal_that_differs_is_caught(monkeypatch):
    """The check itself: a CLI default unlike its field's fails it."""
    from stages.configs import TrainRunConfig

    monkeypatch.setattr(TrainRunConfig.__dataclass_fields__["steps"], "default", 7)
    with pytest.raises(AssertionError, match="--steps: CLI 2000"):
        test_cli_defaults_are_the_config_defaults("train")
