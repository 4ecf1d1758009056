"""Where programs run: devices and processes, the compilation cache, stored executables
and compile-time accounting."""
