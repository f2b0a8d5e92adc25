def frir_register(*a, **k):
    raise NotImplementedError
def information_points(*a, **k):
    raise NotImplementedError
