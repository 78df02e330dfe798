"""``p2v --help`` and the light modules must not pay for torch's import (seconds on a cold start)."""
from __future__ import annotations

import subprocess
import sys


def test_cli_and_study_modules_do_not_import_torch():
    code = ("import sys, encoding, p2v.cli, encoding.study, encoding.base.tsv, encoding.base.errors; "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_lazy_ridge_export_is_the_class():
    import encoding
    from encoding.ridge import RidgeCV

    assert encoding.RidgeCV is RidgeCV


def test_p2v_help_and_every_subcommand_help_load_no_torch():
    """Each ``p2v <command> --help`` runs in a fresh interpreter: argparse only, torch not imported."""
    code = (
        "import sys\n"
        "from p2v.cli import build_parser, main\n"
        "commands = [[]] + [[name] for name in build_parser()._subparsers._group_actions[0].choices]\n"
        "for argv in commands:\n"
        "    try:\n"
        "        main(argv + ['--help'])\n"
        "    except SystemExit:\n"
        "        pass\n"
        "print(len(commands), 'torch' in sys.modules, file=sys.stderr)\n"
    )
    err = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stderr
    n_commands, torch_loaded = err.strip().splitlines()[-1].split()
    assert int(n_commands) > 8  # the subcommands were found and each asked for its help
    assert torch_loaded == "False"


def test_lazy_banded_export_is_the_class():
    import encoding
    from encoding.ridge import BandedRidgeCV

    assert encoding.BandedRidgeCV is BandedRidgeCV
