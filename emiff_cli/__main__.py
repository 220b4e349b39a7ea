import sys

from emiff_cli.main import main

sys.exit(main())
