import sys

from hmdlib.cli import main

sys.exit(main())
