"""`riftd dump`: placeholder until its issue lands."""


def add_parser(sub):
    p = sub.add_parser("dump", help="(not built yet)")
    p.set_defaults(func=lambda args: print("riftd dump: not built yet") or 1)
