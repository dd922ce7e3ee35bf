"""``python -m dds_model.cli``: the ``dds`` command."""

import sys

from dds_model.cli import main

sys.exit(main())
