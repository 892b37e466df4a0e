"""Security of distributed runs: the certificates of ``--secure`` (``certs``). The access-control
list lives in ``shared/transport/acl.py`` (every process builds it); see deploy/SECURITY.md."""
