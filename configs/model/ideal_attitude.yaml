name: ideal_attitude
