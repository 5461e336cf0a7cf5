import sys

from aonet.cli import entry

sys.exit(entry())
