import sys

from textmesh4d.cli import main

sys.exit(main())
