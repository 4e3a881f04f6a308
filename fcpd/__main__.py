import sys

from fcpd.cli import main

sys.exit(main())
