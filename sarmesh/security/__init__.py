"""Mission PKI and Zenoh access control: a mission CA, one certificate per node, and the ACL policy.

``certs`` creates the CA and issues certificates, ``acl`` builds the Zenoh ``access_control`` table from
the key grammar, ``cli`` is ``sarmesh certs``.
"""
