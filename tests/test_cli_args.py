"""The option groups every command shares (aonet/cli/args.py): one comma-list type, one `--bf16` meaning, one
`--device`, one set of extraction flags, parsed the same way by every command that takes them."""

from __future__ import annotations

import argparse

import pytest

from aonet.cli import build_parser
from aonet.cli.args import comma_list, float_range, int_list, int_range, name_list

EXTRACT_FLAGS = (
    "--resolution0",
    "--upsampling-steps",
    "--dense",
    "--threshold",
    "--simplify",
    "--bf16",
    "--chunk",
    "--compile",
)
"""Every command that makes meshes; --refine-steps too where the code can be refined (generate, experiment)."""
MESH_COMMANDS = {  # command -> its required arguments, and its default for --bf16
    "generate": (["--run", "r", "--data", "d", "--out", "o"], False),
    "experiment": (["--data", "d", "--out", "o"], False),
    "reconstruct": (["img.png", "-o", "o", "--run", "r"], None),
    "demo": (["--run", "r"], None),
}


def _subparser(command: str) -> argparse.ArgumentParser:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[command]


def test_comma_lists_are_read_one_way():
    assert name_list(" chair,,lamp ,") == ["chair", "lamp"]
    assert comma_list(float_range(0.0), count=3, what="fractions")("0.7, 0.1,0.2") == [0.7, 0.1, 0.2]
    assert int_list(4, lo=1)("2,2,2,2") == [2, 2, 2, 2]
    for parse, text in (
        (name_list, ","),
        (name_list, ""),
        (int_list(4, lo=1), "1,1"),
        (int_list(4, lo=1), "1,0,1,1"),
        (comma_list(int_range(0), count=2), "1,x"),
        (comma_list(float_range(0.0), count=3), "1,,1"),
    ):
        with pytest.raises(argparse.ArgumentTypeError, match="expected"):
            parse(text)


@pytest.mark.parametrize("command", sorted(MESH_COMMANDS))
def test_every_mesh_command_has_the_same_extraction_flags_and_bf16_meaning(command):
    required, bf16_default = MESH_COMMANDS[command]
    parser = build_parser()
    sub = _subparser(command)
    options = {s for a in sub._actions for s in a.option_strings}
    assert set(EXTRACT_FLAGS) | {"--no-bf16"} <= options, command
    assert ("--refine-steps" in options) is (command in ("generate", "experiment"))
    assert parser.parse_args([command, *required]).bf16 is bf16_default
    assert parser.parse_args([command, *required, "--bf16"]).bf16 is True
    assert parser.parse_args([command, *required, "--no-bf16"]).bf16 is False
    args = parser.parse_args(
        [command, *required, "--resolution0", "16", "--upsampling-steps", "1", "--chunk", "99"]
    )
    from aonet.cli.args import extract_options

    options = extract_options(args)
    assert (options.resolution0, options.upsampling_steps, options.chunk, options.bf16) == (
        16,
        1,
        99,
        bf16_default,
    )


def test_device_is_one_option_with_one_help():
    helps = {}
    for command in ("generate", "reconstruct", "demo", "train-router", "train"):
        action = next(a for a in _subparser(command)._actions if "--device" in a.option_strings)
        helps[command] = action.help.split(" (")[0]
        assert action.default == (None if command == "train" else "auto"), command
    assert len(set(helps.values())) == 1, helps


def test_parsed_lists_reach_the_commands_as_lists():
    parser = build_parser()
    args = parser.parse_args(
        [
            "experiment",
            "--data",
            "d",
            "--out",
            "o",
            "--variants",
            "none,attn12",
            "--extra-variants",
            "adain",
            "--categories",
            "chair,lamp",
        ]
    )
    assert (args.variants, args.extra_variants, args.categories) == (
        ["none", "attn12"],
        ["adain"],
        ["chair", "lamp"],
    )
    assert parser.parse_args(["experiment", "--data", "d", "--out", "o"]).variants == [
        "none",
        "attn12",
        "attn34",
    ]
    args = parser.parse_args(["build-data", "--synthetic", "--out", "o", "--split", "0.8,0.1,0.1"])
    assert args.split == [0.8, 0.1, 0.1]
    args = parser.parse_args(
        ["train-router", "--data", "d", "--out", "o", "--blocks", "2,2,2,2", "--categories", "a"]
    )
    assert (args.blocks, args.categories) == ([2, 2, 2, 2], ["a"])


def test_foreground_ratio_zero_keeps_the_framing_and_unset_is_the_library_default():
    from aonet.cli.reconstruct import _options
    from aonet.images import DEFAULT_FOREGROUND_RATIO
    from aonet.reconstruct import ImageOptions

    base = ["reconstruct", "img.png", "-o", "o", "--run", "r"]
    ratio = {
        text: _options(build_parser().parse_args(base + extra))["image"].foreground_ratio
        for text, extra in (
            ("unset", []),
            ("0", ["--foreground-ratio", "0"]),
            ("0.6", ["--foreground-ratio", "0.6"]),
        )
    }
    assert ratio == {"unset": DEFAULT_FOREGROUND_RATIO, "0": None, "0.6": 0.6}
    assert ImageOptions(foreground_ratio=0).foreground_ratio is None  # the rule lives in the library


@pytest.mark.parametrize(("name", "code"), [("SIGUSR1", 75), ("SIGTERM", 143)])
def test_a_signal_outside_training_ends_the_command_with_its_exit_code(monkeypatch, capsys, name, code):
    """SIGUSR1 / SIGTERM to a non-training command (build-data here) exit 75 / 143 with one line (SLURM requeues
    on 75); the handlers are the defaults again afterwards."""
    import os
    import signal
    import time

    import aonet.cli.data
    from aonet.cli import main

    reached = []

    def command(args):
        os.kill(os.getpid(), getattr(signal, name))
        time.sleep(5)  # the handler raises before this ends
        reached.append(True)
        return 0

    monkeypatch.setattr(aonet.cli.data, "run_build_data", command)
    sig = getattr(signal, name)
    before = signal.signal(sig, signal.SIG_DFL)  # as in a fresh process (an in-process Ray may have set one)
    try:
        t0 = time.monotonic()
        assert main(["build-data", "--synthetic", "--out", "unused"]) == code
        assert time.monotonic() - t0 < 4 and not reached
        assert f"stopped by {name}" in capsys.readouterr().err
        assert signal.getsignal(sig) is signal.SIG_DFL
    finally:
        signal.signal(sig, before)
