import sys

from jaxgrasp._cli import main

sys.exit(main())
