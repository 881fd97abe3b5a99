import sys

from tvc.tools.cli import main

sys.exit(main())
