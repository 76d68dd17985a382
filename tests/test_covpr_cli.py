"""Bad input to ``covpr``: one line ``error: ...`` on stderr, exit 2, no traceback."""

import pytest

from covpr.cli import main


def test_console_script_bad_method_one_line(cli, tmp_path):
    r = cli("covpr", "eval", "--checkpoint", str(tmp_path / "c.pt"), "--data", str(tmp_path),
            "--methods", "single,max", "--out", str(tmp_path / "o"))
    assert r.returncode == 2
    assert r.stderr.startswith("error: --methods: unknown method 'max'") and r.stderr.count("\n") == 1
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("argv,needle", [
    (["train", "nosuch.toml", "--data", "D", "--out", "O"], "no such config"),
    (["train", "smoke", "--data", "D", "--out", "O", "--set", "train.bogus=1"], "unknown key"),
    (["train", "smoke", "--data", "D", "--out", "O", "--set", "model.layer=layer9"], "model.layer"),
    (["train", "smoke", "--data", "{tmp}", "--out", "{tmp}/run"], "missing or incomplete"),
    (["train", "smoke", "--data", "D", "--out", "{tmp}/run", "--resume"], "--resume"),
    (["eval", "--checkpoint", "{tmp}/nope.pt", "--data", "D", "--out", "{tmp}/e"], "no such checkpoint"),
    (["eval", "--checkpoint", "{tmp}/junk.pt", "--data", "D", "--out", "{tmp}/e2"], "not a readable covpr checkpoint"),
    (["frobnicate"], "invalid choice"),
    (["train"], "required"),
])
def test_bad_inputs_exit_2(argv, needle, tmp_path, capsys):
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own errors
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("error:") and needle in err and err.count("\n") == 1, err
