"""palm-eval and palm-demo share one reading of --ckpt / --preset / --random-init."""

import argparse

import pytest

from palm.eval.served_model import add_served_model_args, check_served_model, served_model_args
from palm_client.usage import UsageError


def _parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_served_model_args(p, ckpt_help="c", random_init_help="r")
    args = p.parse_args(list(argv))
    check_served_model(args)
    return args


@pytest.mark.parametrize(
    ("argv", "serve"),
    [
        ((), []),
        (("--ckpt", "runs/x"), ["--ckpt", "runs/x"]),
        (("--preset", "tiny", "--random-init"), ["--preset", "tiny", "--random-init"]),
        (("--random-init", "paper"), ["--preset", "paper", "--random-init"]),
    ],
)
def test_the_palm_serve_arguments(argv, serve):
    assert served_model_args(_parse(*argv)) == serve


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (("--random-init",), "--random-init"),
        (("--preset", "tiny"), "--preset"),
        (("--random-init", "huge"), "--random-init"),
        (("--preset", "tiny", "--random-init", "paper"), "--random-init"),
        (("--ckpt", "runs/x", "--preset", "tiny", "--random-init"), "--random-init"),
    ],
)
def test_combinations_naming_no_single_model_name_the_flag(argv, flag):
    with pytest.raises(UsageError) as err:
        _parse(*argv)
    assert err.value.flag == flag
