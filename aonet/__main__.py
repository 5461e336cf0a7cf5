import sys

from aonet.cli import main

sys.exit(main())
