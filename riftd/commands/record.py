"""`riftd record`: placeholder until its issue lands."""


def add_parser(sub):
    p = sub.add_parser("record", help="(not built yet)")
    p.set_defaults(func=lambda args: print("riftd record: not built yet") or 1)
