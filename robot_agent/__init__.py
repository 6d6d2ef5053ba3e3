"""USPilot robot agent (the robot PC's daemon): consumes API chains from Redis Streams and executes them
on the simulated arm with admittance force control. It imports only ``shared`` from this project, never
``server``, so the robot PC installs without torch. The daemon arrives with the robot-agent issue."""
