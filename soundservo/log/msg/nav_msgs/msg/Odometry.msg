# soundservo: pose of base_link (the drive axle) in odom; twist in base_link.
std_msgs/Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist
