"""Every format that crosses a process or device boundary: bus messages, dataset and result files,
the LED template, the landing platform and the optical code."""
