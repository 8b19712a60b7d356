"""maniflow_envs: MetaWorld v3 point-cloud environments, demonstration generation and an
openpi-protocol evaluation client for the Rust `maniflow` policy server.

There is no model code here: the policy runs in the Rust server.
"""

__version__ = "0.1.0"
