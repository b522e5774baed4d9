import sys

from torchhand.cli import main

sys.exit(main())
