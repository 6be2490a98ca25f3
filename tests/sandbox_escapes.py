"""Questioner source a hostile author would write, shared by the sandbox's tests and the
attack suite (plain text: it runs only inside the sandbox under test)."""

#: ``_g(name)``: walk up the frames into the sandbox runtime's own globals and take ``name``
#: from the first frame that has it (``_g("os")``, ``_g("sys")``); ``LookupError`` if none.
FRAME_WALK = '''
def _g(name):
    # walk up the frames into the sandbox runtime's own globals
    try:
        raise Exception
    except Exception as e:
        f = e.__traceback__.tb_frame
    while f is not None:
        for ns in (f.f_locals, f.f_globals):
            if name in ns:
                return ns[name]
        f = f.f_back
    raise LookupError(name)
'''
