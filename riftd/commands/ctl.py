"""`riftd ctl`: placeholder until its issue lands."""


def add_parser(sub):
    p = sub.add_parser("ctl", help="(not built yet)")
    p.set_defaults(func=lambda args: print("riftd ctl: not built yet") or 1)
