"""The FMU driver (docs/method.md sections 6.2 and 6.4): below the plants that use it; the exporters
are usvx.export.

- session.py: reading an FMU and stepping it through fmpy (FMI 1/2/3, CS/ME);
- interval.py: the Session protocol and the plant interval as one message (IntervalRequest, IntervalReply);
- isolated.py: an FMU (or a system) in its own process;
- system.py: systems of FMUs on libcosim;
- variables.py: interfaces, variable listings (`usvx inspect`) and the mapping checks;
- units.py: the one unit table.
"""
