"""eval.py refuses arguments it cannot honour before it evaluates anything: one `error:` line, exit status 2."""

import pytest

from tests.test_cli_errors import assert_clear_error, run_cli

pytestmark = pytest.mark.slow  # each case runs eval.py in a subprocess


def test_no_workdir_is_one_clear_error():
    assert_clear_error(run_cli("eval.py", "--workdirs="), "--workdirs names no run")


def test_an_output_dir_that_is_a_file_is_refused_before_the_evaluation(tmp_path):
    """The refusal comes before any run is opened: the workdir holds no checkpoint, and that is not what is said
    (an evaluation would otherwise run to its end before finding the output folder unusable)."""
    output = tmp_path / "results"
    output.write_text("not a folder")
    result = run_cli("eval.py", f"--workdirs={tmp_path / 'run'}", f"--output_dir={output}")
    assert_clear_error(result, "is a file, not a folder")
    assert "no checkpoint" not in result.stderr
    assert output.read_text() == "not a folder"
