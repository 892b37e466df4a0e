"""``poscon launch``: one distributed run placed over several hosts (a placement file).

    placement   the file's frozen records, parsed and validated (pure: no process, no network)
    hosts       running a program on a host through its command prefix (checks, copies, kills)
    launch      the run itself: probe, copy and compare, start, watch, gather, tear down
"""
