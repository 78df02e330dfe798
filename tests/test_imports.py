"""``p2v --help`` and the light modules must not pay for torch's import (seconds on a cold start)."""
from __future__ import annotations

import subprocess
import sys


def test_cli_and_study_modules_do_not_import_torch():
    code = ("import sys, encoding, encoding.cli, encoding.study, encoding.tsv, encoding.errors; "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_lazy_ridge_export_is_the_class():
    import encoding
    from encoding.ridge import RidgeCV

    assert encoding.RidgeCV is RidgeCV
