import sys

from lgrl_trainer.tools.experiments import main

sys.exit(main())
