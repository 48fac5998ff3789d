"""Purpose-built FMUs for the tests (README "Reliability", docs/method.md section 6.2): usvx's own
export of the paper's plant (FMI 2 CS) with C code run by fmi2DoStep from a given time on, recompiled
with the exporter's gcc flags. Until that time each behaves exactly as the good FMU.

The code may call `usvx_test_mark()` (MARK): it creates the file named by the environment variable
USVX_TEST_MARKER (once per process; nothing if the variable is unset), so that a test can wait for
the FMU to have reached a step instead of sleeping a fixed time. fcntl.h, unistd.h, time.h, stdio.h
and stdlib.h are included.

Shared by tests/test_fmu_isolation.py and tests/test_step_timeout.py.
"""
from __future__ import annotations

import shutil
import tempfile
import zipfile
from pathlib import Path

from conftest import ROOT
from usvx.export.plant import PLATFORM, c_sources, compile_c, export_fmu, zip_fmu
from usvx.spec.loader import load_model
from usvx.spec.scenario import Scenario

ANCHOR = 'if (i->phase != RUNNING) return fail(i, "fmi2DoStep", "call fmi2ExitInitializationMode first");'
INCLUDES = "#include <string.h>"  # the helpers go after this line of usvx/export/c/fmi2.c
MARK = "usvx_test_mark();"
MARKER_ENV = "USVX_TEST_MARKER"
_HELPERS = r"""
#include <fcntl.h>
#include <time.h>
#include <unistd.h>

/* create the file named by $USVX_TEST_MARKER, once per process (tests/fmu_builders.py) */
static void usvx_test_mark(void) {
    static int done = 0;
    const char *path = getenv("USVX_TEST_MARKER");
    if (done || path == NULL) return;
    done = 1;
    int fd = open(path, O_WRONLY | O_CREAT | O_TRUNC, 0644);
    if (fd >= 0) close(fd);
}
"""


def good_fmu(out: Path) -> Path:
    """usvx's export of scenarios/paper.yaml's plant, FMI 2 CS."""
    return export_fmu(load_model(ROOT / "scenarios" / "paper.yaml", Scenario), out, fmi_version=2)


def build_fmu(good: Path, code: str, out: Path, from_t: float = 1.0) -> Path:
    """The good FMU with `code` (C statements) run by fmi2DoStep in every step from t = from_t s on."""
    root = Path(tempfile.mkdtemp(prefix="usvx-test-fmu-"))
    try:
        with zipfile.ZipFile(good) as z:
            z.extractall(root)
        src = root / "sources" / "fmi2.c"
        text = src.read_text()
        assert text.count(ANCHOR) == 1, "fmi2DoStep of usvx/export/c/fmi2.c changed: update ANCHOR"
        assert text.count(INCLUDES) == 1, "the includes of usvx/export/c/fmi2.c changed: update INCLUDES"
        text = text.replace(INCLUDES, INCLUDES + "\n" + _HELPERS, 1)
        guard = f"if (currentCommunicationPoint >= {from_t - 5e-4!r})"  # t is a sum of steps: 1 s may be 0.99999...
        src.write_text(text.replace(ANCHOR, ANCHOR + f"\n    {guard} {{ {code} }}"))
        (so,) = (root / "binaries" / PLATFORM[2]).glob("*.so")
        compile_c(root / "sources", c_sources(2), so)
        return zip_fmu(root, out)
    finally:
        shutil.rmtree(root)

