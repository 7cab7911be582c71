"""Bad numbers on any command line end in one readable line and exit status 2, never a traceback."""

import pytest

from hil_bridge.cli import main

THETA = "0.5,0.5,0.5,0.5,0.5,0.5"


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["bench", "sim-speed", "--batch", "0"], "argument --batch: must be >= 1"),
        (["bench", "sim-speed", "--repeats", "x"], "argument --repeats: expected an integer"),
        (["bench", "latency", "--repeats", "0"], "argument --repeats: must be >= 1"),
        (["bench", "regret", "--trials", "0"], "argument --trials: must be >= 1"),
        (["bench", "regret", "--n-hf", "-2"], "argument --n-hf: must be >= 1"),
        (["bench", "optima", "--log2-n", "0"], "argument --log2-n: must be in 1..24"),
        (["bench", "optima", "--log2-n", "100"], "argument --log2-n: must be in 1..24"),
        (["bench", "regret", "--seed", "-1"], "argument --seed: must be >= 0"),
        (["bench", "regret", "--studies", ""], "--studies: give at least one name"),
        (["bench", "regret", "--out", "/no/such/dir/r.json"], "does not exist"),
        (["bench", "sim-speed", "--out", "/no/such/dir/s.json"], "does not exist"),
        (["bench", "bridge", "--out", "/"], "is a directory"),
        (["sim", "--theta", THETA, "--failure-cost", "0"], "argument --failure-cost: must be > 0"),
        (["stage1", "--out", "x.json", "--failure-cost", "0"], "argument --failure-cost"),
        (["stage1", "--out", "x.json", "--seed", "-1"], "argument --seed: must be >= 0"),
        (["demo", "--seed", "-1"], "argument --seed: must be >= 0"),
        (["demo", "--out", "/proc/hil-tune-demo"], "--out: cannot create"),
        (["sim", "--theta", THETA, "--weights", "0,0,0"], "at least one weight must be > 0"),
        (["stage1", "--out", "x.json", "--weights", "0,0,0"], "at least one weight must be > 0"),
        (["sim", "--theta", THETA, "--failure-cost", "nan"], "argument --failure-cost"),
        (["sim", "--theta", THETA, "--failure-cost", "-1"], "argument --failure-cost"),
        (["stage1", "--out", "x.json", "--init", "1"], "argument --init: must be >= 2"),
        (["stage1", "--out", "x.json", "--ei", "-1"], "argument --ei: must be >= 0"),
        (["demo", "--ipv", "-1"], "argument --ipv: must be >= 0"),
        (["demo", "--laps", "0"], "argument --laps: must be >= 1"),
        (["demo", "--time-scale", "inf"], "argument --time-scale"),
        (["lap", "--theta", THETA, "--timeout", "0"], "argument --timeout: must be > 0"),
        (["lap", "--theta", THETA, "--max-lost", "-1"], "argument --max-lost: must be >= 0"),
        (["lap", "--theta", THETA, "--failure-cost", "inf"], "argument --failure-cost"),
        (["replay", "x.mcap", "--max-lost", "-1"], "argument --max-lost: must be >= 0"),
        (["console", "--time-scale", "-2"], "argument --time-scale"),
        (["sim-ecu", "--interface", "virtual", "--channel", "c", "--heartbeat-timeout", "0"],
         "argument --heartbeat-timeout: must be > 0"),
        (["nosuch"], "invalid choice: 'nosuch'"),
        (["bench", "regret", "--studies", "study1,mars"], "unknown scenario 'mars'"),
    ],
)
def test_bad_numbers_exit_2_with_one_line(capsys, argv, fragment):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert err.startswith("hil-tune")


def test_help_still_exits_0(capsys):
    assert main(["bench", "sim-speed", "--help"]) == 0
    assert "--batch" in capsys.readouterr().out


def test_regret_records_the_command_that_reproduces_it():
    # A result file must say how to get it again: another seed's or study's run that recorded
    # plain "hil-tune bench regret" would be mistaken for the committed Fig. 6.
    import shlex

    from hil_bridge.cli import build_parser
    from hil_bridge.commands.bench.regret import _command

    parser = build_parser()
    argv = ["bench", "regret", "--studies", "study3", "--methods", "ar1,sfgp", "--seed", "1",
            "--trials", "3", "--n-hf", "8", "--prior", "paper"]
    args = parser.parse_args(argv)
    command = _command(args, ["study3"], ["ar1", "sfgp"])
    again = parser.parse_args(shlex.split(command)[1:])
    assert {k: v for k, v in vars(again).items() if k != "func"} == {
        k: v for k, v in vars(args).items() if k != "func"}
    defaults = parser.parse_args(["bench", "regret"])
    assert _command(defaults, ["study1", "study2", "study3"], ["ar1"]) == "hil-tune bench regret"
