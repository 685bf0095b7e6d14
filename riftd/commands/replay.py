"""`riftd replay`: placeholder until its issue lands."""


def add_parser(sub):
    p = sub.add_parser("replay", help="(not built yet)")
    p.set_defaults(func=lambda args: print("riftd replay: not built yet") or 1)
