import sys

from vesselhex.cli import main

sys.exit(main())
