"""The command lines refuse a bad value with argparse's usage line and exit status 2, before
running anything: the shared argument types of bicpo_wbc.cli and the choices of each option."""

import argparse

import pytest

from bicpo_wbc import cli


@pytest.mark.parametrize(
    ("parse", "text", "value"),
    [
        (cli.positive_int, "3", 3),
        (cli.non_negative_int, "0", 0),
        (cli.positive_float, "1e-4", 1e-4),
        (cli.fraction, "0.3", 0.3),
        (cli.fraction, "1", 1.0),
    ],
)
def test_good_values_parse(parse, text, value):
    assert parse(text) == value


@pytest.mark.parametrize(
    ("parse", "text"),
    [
        (cli.positive_int, "0"),
        (cli.positive_int, "2.5"),
        (cli.positive_int, "many"),
        (cli.non_negative_int, "-1"),
        (cli.positive_float, "0"),
        (cli.positive_float, "nan"),
        (cli.positive_float, "inf"),
        (cli.positive_float, "-3e-4"),
        (cli.fraction, "1.5"),
        (cli.fraction, "-0.1"),
        (cli.fraction, "nan"),
    ],
)
def test_bad_values_raise_argparses_type_error(parse, text):
    with pytest.raises(argparse.ArgumentTypeError, match=repr(text)):
        parse(text)


@pytest.mark.parametrize(
    ("module", "argv", "message"),
    [
        ("bicpo_wbc.pipeline", ["--robot", "panda", "--out", "x", "--steps", "0"], "--steps: '0': expected an integer >= 1"),
        ("bicpo_wbc.pipeline", ["--robot", "ur5", "--out", "x"], "invalid choice: 'ur5'"),
        ("bicpo_wbc.pipeline", ["--robot", "panda", "--out", "x", "--history-dropout", "2"], "expected a number in"),
        ("bicpo_wbc.diagnose", ["--bundle", "b", "--robot", "ur5"], "invalid choice: 'ur5'"),
        ("bicpo_wbc.diagnose", ["--bundle", "b", "--episodes", "-2"], "--episodes: '-2': expected an integer >= 1"),
        ("bicpo_wbc.train.imitation", ["--robot", "panda", "--data", "d", "--out", "o", "--lr", "0"], "--lr: '0'"),
        ("bicpo_wbc.sim.ik_audit", ["--chunks", "0"], "--chunks: '0': expected an integer >= 1"),
        ("bicpo_wbc.data", ["rewrite"], "the following arguments are required: root"),
    ],
)
def test_command_lines_refuse_bad_values_with_exit_status_2(module, argv, message, capsys):
    import importlib

    main = importlib.import_module(module).main
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
