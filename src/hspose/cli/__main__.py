import sys

from hspose.cli import main

sys.exit(main())
