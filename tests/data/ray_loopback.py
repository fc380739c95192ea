"""`ray start`/`ray stop` for a test cluster on the loopback address only.

Ray rewrites a node address of 127.0.0.1 to the address by which the machine reaches the internet
(``services.resolve_ip_for_localhost``), and a driver or node without one takes that address too;
a test cluster must not use any address but the loopback one. This runs Ray's own command line
with both turned off: ``python ray_loopback.py start --head --node-ip-address 127.0.0.1 ...``.
``patch_driver()`` does the same for the process that connects as a driver.
"""

import sys

LOOPBACK = "127.0.0.1"


def patch_driver(setattr_=setattr) -> None:
    """Make this process's Ray keep 127.0.0.1 as it is (``setattr_``: e.g. a MonkeyPatch's)."""
    import ray._private.services as services
    import ray.util

    setattr_(services, "resolve_ip_for_localhost", lambda host: host)
    setattr_(services, "get_node_ip_address", lambda address=None: LOOPBACK)
    setattr_(ray.util, "get_node_ip_address", lambda address=None: LOOPBACK)


if __name__ == "__main__":
    patch_driver()
    from ray.scripts.scripts import main

    sys.argv = ["ray", *sys.argv[1:]]
    main()
