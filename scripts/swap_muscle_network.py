"""Writes a policy export with the muscle network of another export of the same model.

    python scripts/swap_muscle_network.py --policy runs/gait/policy.pt --muscles-from OLD.pt --out new.pt

For pairing a policy with a muscle network that serves it better than the one it was trained with (run 4
in reports/policy_training.md: its own network, regressed on its rollouts, kept agents up for less time
than run 3's). Evaluate the result (scripts/eval_policy.py) before shipping it.
"""

from __future__ import annotations

import argparse
import os
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from gaitwarp.learn.policy_io import replace_muscle_network  # noqa: E402


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", required=True, help="the export whose policy, value and options are kept")
    parser.add_argument("--muscles-from", required=True, help="the export whose muscle network is taken")
    parser.add_argument("--out", required=True, help="the export to write (may be --policy itself)")
    args = parser.parse_args(argv)
    for path in (args.policy, args.muscles_from):
        if not os.path.isfile(path):
            raise SystemExit(f"swap_muscle_network: {path!r}: file not found")
    try:
        payload = replace_muscle_network(args.policy, args.muscles_from, args.out)
    except ValueError as e:
        raise SystemExit(f"swap_muscle_network: {e}") from None
    print(f"wrote {args.out}: the policy of {args.policy} (iteration {payload['iteration']}) with the muscle "
          f"network of {payload['muscle_network_source']}")


if __name__ == "__main__":
    main()
