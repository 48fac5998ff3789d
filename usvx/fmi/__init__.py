"""Everything FMI (docs/method.md sections 6.2 and 7).

- session.py: reading an FMU and stepping it through fmpy (FMI 1/2/3, CS/ME);
- interval.py: the Session protocol and the plant interval as one message (IntervalRequest, IntervalReply);
- variables.py: interfaces, variable listings (`usvx inspect`) and the mapping checks;
- units.py: the one unit table;
- model.py, export.py, c/: the native plant FMU exporter (CasADi-generated C, usvx's FMI wrappers).
"""
