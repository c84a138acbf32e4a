import sys

from arforcing.cli import main

sys.exit(main())
