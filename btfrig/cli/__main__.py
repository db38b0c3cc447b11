import sys

from btfrig.cli import main

sys.exit(main())
