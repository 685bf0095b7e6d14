"""`riftd render`: placeholder until its issue lands."""


def add_parser(sub):
    p = sub.add_parser("render", help="(not built yet)")
    p.set_defaults(func=lambda args: print("riftd render: not built yet") or 1)
