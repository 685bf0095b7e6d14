"""`riftd run`: placeholder until its issue lands."""


def add_parser(sub):
    p = sub.add_parser("run", help="(not built yet)")
    p.set_defaults(func=lambda args: print("riftd run: not built yet") or 1)
