"""The entry point of ``abhm`` and ``python -m abhm_cli``: the signal policy (abhm_cli.interrupts)
before anything else is imported. The command line's imports take 0.3-0.5 s; a Ctrl-C, SIGTERM or
SIGHUP during them ends abhm with its exit code (130, 143, 129), never by the signal."""

import os
import sys


def main() -> None:
    from abhm_cli import interrupts

    interrupts.install_for_process()
    try:
        from abhm_cli.cli import run
    except KeyboardInterrupt:
        interrupts.ignore_from_now()
        try:
            sys.stderr.write("Error: interrupted\n")
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        os._exit(interrupts.exit_code())
    run()


if __name__ == "__main__":
    main()
