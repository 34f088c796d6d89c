"""A small child process for the supervisor tests (run as ``python -m lab_child`` from test/).

Options:
  --lines N           print N numbered lines first (``line i``)
  --die-after S       exit with status 3 after S seconds, printing a last words line
  --grandchild FILE   start a grandchild (sleep) and write its pid to FILE
  --ignore-sigint     ignore SIGINT (the supervisor must escalate)
  --pidfile FILE      write own pid to FILE
  --print-env         print the ROS environment variables and exit
It prints ``ready`` and then sleeps until a signal; on SIGINT/SIGTERM it prints ``got SIGNAME``.
"""
import argparse
import os
import signal
import subprocess
import sys
import time


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('--lines', type=int, default=0)
    ap.add_argument('--die-after', type=float, default=0.0)
    ap.add_argument('--grandchild')
    ap.add_argument('--ignore-sigint', action='store_true')
    ap.add_argument('--pidfile')
    ap.add_argument('--print-env', action='store_true')
    args = ap.parse_args()
    if args.print_env:
        for key in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_LOCALHOST_ONLY'):
            print(f'{key}={os.environ.get(key)}', flush=True)
        return 0
    got = []

    def handler(signum, frame):
        got.append(signum)
        print(f'got {signal.Signals(signum).name}', flush=True)

    signal.signal(signal.SIGINT, signal.SIG_IGN if args.ignore_sigint else handler)
    signal.signal(signal.SIGTERM, handler if not args.ignore_sigint else signal.SIG_IGN)
    if args.pidfile:
        with open(args.pidfile, 'w') as f:
            f.write(str(os.getpid()))
    for i in range(args.lines):
        print(f'line {i}', flush=True)
    if args.grandchild:
        proc = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)'])
        with open(args.grandchild, 'w') as f:
            f.write(str(proc.pid))
    print('ready', flush=True)
    start = time.monotonic()
    while not got:
        time.sleep(0.02)
        if args.die_after and time.monotonic() - start > args.die_after:
            print('last words: something broke', flush=True)
            return 3
    return 0


if __name__ == '__main__':
    sys.exit(main())
