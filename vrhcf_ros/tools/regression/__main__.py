"""`python -m vrhcf_ros.tools.regression BAG`: see `vrhcf_ros.tools.regression.harness.main`."""
from vrhcf_ros.tools.regression.harness import main

if __name__ == '__main__':
    raise SystemExit(main())
