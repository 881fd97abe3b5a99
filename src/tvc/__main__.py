import sys

from tvc.cli import main

sys.exit(main())
