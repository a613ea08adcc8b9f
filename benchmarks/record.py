"""What a benchmark's results file records beside its measurements: the command's arguments, the date, and the
commit, package versions and machine (jax_ddqn.run_dir.run_info), so its page can say what ran where."""

from __future__ import annotations

import sys
import time

from jax_ddqn.run_dir import run_info


def record(args, **measured) -> dict:
    return dict(
        measured,
        args=dict(vars(args), out=str(args.out), page=str(args.page), argv=" ".join(sys.argv[1:])),
        date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        **run_info(),
    )
