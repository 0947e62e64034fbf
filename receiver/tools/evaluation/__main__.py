"""``python -m receiver.tools.evaluation``: occ-eval."""

import sys

from receiver.tools.evaluation.run import main

sys.exit(main())
