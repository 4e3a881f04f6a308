import sys

from fcpd.cli import main

# Guarded: the tuner's worker process (forkserver) re-imports the main module.
if __name__ == "__main__":
    sys.exit(main())
