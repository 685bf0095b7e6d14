"""`riftd watch`: placeholder until its issue lands."""


def add_parser(sub):
    p = sub.add_parser("watch", help="(not built yet)")
    p.set_defaults(func=lambda args: print("riftd watch: not built yet") or 1)
