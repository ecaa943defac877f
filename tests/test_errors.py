"""One exception family: every error a user can cause is an InputError, and reaches the
CLI as one line on stderr with exit status 2."""

import pytest

from tpgen import errors


def test_every_user_error_is_an_input_error():
    from tpgen.errors import BuildError
    from tpgen.target.firmware import FirmwareBuildError, FloatLinkedError, TargetToolError
    from tpgen.tp.hull import HullError
    from tpgen.target.protocol import PilError
    for cls in (BuildError, FirmwareBuildError, FloatLinkedError, TargetToolError,
                HullError, PilError):
        assert issubclass(cls, errors.InputError)
        assert getattr(errors, cls.__name__) is cls          # defined once
    for name in errors.__all__:
        assert issubclass(getattr(errors, name), errors.InputError)


def test_stage_errors_read_as_their_message():
    assert str(errors.TargetToolError("make not found on PATH")) == "make not found on PATH"
    assert str(errors.HullError("U", "must be non-empty")) == "U: must be non-empty"
    e = errors.FloatLinkedError("links float helpers", symbols=["__aeabi_fadd"])
    assert isinstance(e, errors.FirmwareBuildError) and e.symbols == ["__aeabi_fadd"]


@pytest.mark.parametrize("args,needle", [
    (["sil", "--duration", "0.1"], "gcc"),
    (["sil", "--sweep", "1", "--duration", "0.1"], "gcc"),       # was a traceback
    (["firmware"], "make"),
    (["pil", "--duration", "0.01"], "gcc"),
])
def test_a_missing_tool_is_one_line_and_exit_2(cli, dsp_dir, tmp_path, args, needle):
    env = {"PATH": "/nonexistent", "TPGEN_CACHE_DIR": str(tmp_path / "cache")}
    r = cli(args[0], dsp_dir, *args[1:], env=env)
    assert r.returncode == 2, r.stderr
    assert r.stdout == "" and len(r.stderr.strip().splitlines()) == 1
    assert needle in r.stderr and "Traceback" not in r.stderr
