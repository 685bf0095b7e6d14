"""`riftd doctor`: placeholder until its issue lands."""


def add_parser(sub):
    p = sub.add_parser("doctor", help="(not built yet)")
    p.set_defaults(func=lambda args: print("riftd doctor: not built yet") or 1)
