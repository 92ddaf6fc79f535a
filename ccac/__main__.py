import sys

from ccac.cli import main

sys.exit(main())
