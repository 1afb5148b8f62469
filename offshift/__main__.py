import sys

from offshift.cli import main

sys.exit(main())
