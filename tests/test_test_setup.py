"""The test suite's own set-up rules (tests/conftest.py): third-party files that CI provides make a
test fail under CI when they are missing, and skip with one line on a bare clone."""
import pytest

from conftest import dp_ship_folder


def test_dp_ship_tests_skip_on_a_bare_clone_and_fail_under_ci(monkeypatch, tmp_path):
    monkeypatch.delenv("USVX_DP_SHIP", raising=False)
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="USVX_DP_SHIP is not set"):
        dp_ship_folder()
    monkeypatch.setenv("CI", "1")
    with pytest.raises(pytest.fail.Exception, match="USVX_DP_SHIP is not set.*CI provides it"):
        dp_ship_folder()
    monkeypatch.delenv("CI")
    monkeypatch.setenv("USVX_DP_SHIP", str(tmp_path))  # set, but no FMUs there: fails everywhere
    with pytest.raises(pytest.fail.Exception, match="lacks OSOM.fmu"):
        dp_ship_folder()
