"""``python -m service`` is ``travmap``."""

import sys

from service.children import watch_parent
from service.cli import main

# Started by a travmap command (demo, soak, bench): end when that parent ends.
watch_parent()
sys.exit(main())
