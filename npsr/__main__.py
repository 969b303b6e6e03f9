import sys

from npsr.cli import main

sys.exit(main())
