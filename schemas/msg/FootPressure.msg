# grf_audit_msgs/msg/FootPressure
# Normal forces measured at the contact points of one foot sole, one value per point, in the order
# the robot configuration lists the foot's contact points. Positive = the ground pushes the sole up.
std_msgs/Header header
# Names of the contact points (e.g. "p1" ... "p4"); may be empty when the configuration gives them.
string[] point_names
# Normal force at each point, N.
float64[] normal_force
