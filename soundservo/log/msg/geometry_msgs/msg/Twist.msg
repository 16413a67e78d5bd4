# soundservo: linear.x = u (m/s), angular.z = omega (rad/s, > 0 turns left)
Vector3 linear
Vector3 angular
