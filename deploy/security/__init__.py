"""Security: the keys of a pair (``keys``: a CA, mutual-TLS certificates per process,
the Zenoh access rules), made by ``teleop keys init`` and applied to every link."""
