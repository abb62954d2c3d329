report: {profile: study}
