import sys

from lgrl_trainer.tools.experiments.command import main

sys.exit(main())
