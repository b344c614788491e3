import sys

from mpp_env.cli import main

sys.exit(main())
